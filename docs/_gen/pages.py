"""The pages made at build time: one per algorithm, the CLI reference, the benchmark log.

Nothing here is copied by hand. An algorithm page reads the registry (``helmsman.algos.ALGORITHMS``:
the spec's summary, its module's docstring, its config's defaults and field docs, its presets) and
``benchmarks/results.json`` (the measured figures, each with its command, date and machine); the
CLI reference runs each command's own ``--help``; the benchmark pages are ``benchmarks/README.md``
and ``benchmarks/RESULTS.md`` with the links that point outside the site made plain text. A new
algorithm in the registry, a new flag or a new result in ``results.json`` is on the site at the
next build.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import sys
from dataclasses import MISSING, fields
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "benchmarks" / "results.json"

COMMANDS = ["evaluate", "export", "enjoy", "sweep", "report", "study"]
"""The subcommands whose ``--help`` the CLI reference shows, after ``train`` and its algorithms
(``tune ALGO --help`` is shown per algorithm on the ``tune`` line below)."""


def results() -> dict[str, Any]:
    """``benchmarks/results.json``: the headline results and the seed's claims as measured."""
    return json.loads(RESULTS.read_text())


def anchor(heading: str) -> str:
    """The anchor MkDocs gives ``heading`` (Python-Markdown's toc slug of its plain text)."""
    from markdown.extensions.toc import slugify

    return slugify(heading.replace("`", ""), "-")


def results_link(section: str) -> str:
    return f"../benchmarks/results.md#{anchor(section)}"


def cell(text: Any) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


# -- the CLI ---------------------------------------------------------------------------------------
def help_text(argv: list[str]) -> str:
    """What ``helmsman ARGV`` prints (``--help``), captured in this process, 100 columns wide."""
    from helmsman.tools.cli import main

    os.environ["COLUMNS"] = "100"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(io.StringIO()):
        try:
            main(argv)
        except SystemExit:
            pass
    return "\n".join(line.rstrip() for line in buf.getvalue().splitlines()).strip("\n")


def cli_page() -> str:
    from helmsman.algos import ALGORITHMS

    parts = [
        "# CLI reference\n",
        "Generated at build time from the commands' own `--help` (the flags' help is their "
        "config field's docstring), so it is the installed version's. Every flag of "
        "`helmsman train ALGO` is stored in the run's `config.json`.\n",
        "## helmsman\n", "```text\n" + help_text(["--help"]) + "\n```\n",
        "## helmsman train\n", "```text\n" + help_text(["train", "--help"]) + "\n```\n",
        "### helmsman train --resume\n",
        "```text\n" + help_text(["train", "--resume", "--help"]) + "\n```\n",
    ]
    for name in ALGORITHMS:
        parts += [f"### helmsman train {name}\n",
                  "```text\n" + help_text(["train", name, "--help"]) + "\n```\n"]
    for command in COMMANDS:
        parts += [f"## helmsman {command}\n",
                  "```text\n" + help_text([command, "--help"]) + "\n```\n"]
    parts += ["## helmsman tune\n", "`helmsman tune ALGO --help` lists ALGO's search space; "
              "for SAC:\n", "```text\n" + help_text(["tune", "sac", "--help"]) + "\n```\n"]
    return "\n".join(parts)


# -- the algorithms --------------------------------------------------------------------------------
def module_doc(spec: Any) -> str:
    """The docstring of the module that defines ``spec``'s config: what the algorithm is, its
    paper and the details that matter, as its author wrote them."""
    module = sys.modules[spec.config.__module__]
    return rest_to_markdown((module.__doc__ or "").strip())


def rest_to_markdown(text: str) -> str:
    """The reST of a docstring as Markdown: ``code`` and :role:`target` as code, ``::`` blocks
    as code blocks."""
    text = re.sub(r":[a-z]+:`~?([^`]+)`", r"`\1`", text)
    text = re.sub(r"``([^`]+)``", r"`\1`", text)
    lines, out, in_block = text.splitlines(), [], False
    for line in lines:
        if in_block and line and not line.startswith("    "):
            out.append("```")
            in_block = False
        if line.rstrip().endswith("::") and not in_block:
            out += [line.rstrip()[:-1], "", "```text"]
            in_block = True
            continue
        out.append(line[4:] if in_block else line)
    if in_block:
        out.append("```")
    return "\n".join(out)


def field_default(f: Any) -> Any:
    if f.default is not MISSING:
        return f.default
    return f.default_factory() if f.default_factory is not MISSING else ""


def defaults_table(spec: Any) -> str:
    """The algorithm's own settings (not the run and logging ones every algorithm shares)."""
    from helmsman.tools.cli import _field_docs
    from helmsman.training.config import RunSettings

    shared = {f.name for f in fields(RunSettings)}
    docs = _field_docs(spec.config)
    rows = ["| flag | default | meaning |", "| --- | --- | --- |"]
    for f in fields(spec.config):
        if f.name not in shared:
            flag = "--" + f.name.replace("_", "-")
            rows.append(f"| `{flag}` | `{cell(field_default(f))}` | {cell(docs.get(f.name, ''))} |")
    return "\n".join(rows)


def presets_table(spec: Any) -> str:
    if not spec.presets:
        return "No presets: the defaults above are the recipe."
    rows = ["| preset | values (on top of the defaults) |", "| --- | --- |"]
    for name, values in spec.presets.items():
        shown = ", ".join(f"`{k}={v!r}`" for k, v in values.items()) or "the defaults"
        rows.append(f"| `{name}` | {cell(shown)} |")
    for name, families in spec.env_presets.items():
        for family, values in families.items():
            shown = ", ".join(f"`{k}={v!r}`" for k, v in values.items())
            rows.append(f"| `{name}` on {family} | {cell(shown)} |")
    auto = ("`--preset auto` (the default) picks `pendulum` for Pendulum ids and `mujoco` for "
            "MuJoCo ids where the algorithm has them; `--preset none` keeps the plain defaults; "
            "a flag you give overrides the preset.")
    return "\n".join(rows) + "\n\n" + auto


def results_table(rows: list[dict[str, Any]], with_algo: bool = False) -> str:
    head = ["algorithm"] if with_algo else []
    out = ["| " + " | ".join([*head, "what", "env", "budget, seeds", "helmsman", "peer",
                              "command, date, machine"]) + " |",
           "| " + " | ".join(["---"] * (len(head) + 6)) + " |"]
    for r in rows:
        algo = [f"[{r['algo']}]({r['algo']}.md)"] if with_algo else []
        where = (f"`{cell(r['command'])}`; {r['date']}; {cell(r['machine'])} "
                 f"([log]({results_link(r['section'])}))")
        out.append("| " + " | ".join([*algo, f"{r['kind']}: {cell(r['metric'])}", cell(r["env"]),
                                      f"{cell(r['budget'])}, seeds {r['seeds']}",
                                      cell(r["helmsman"]), cell(r["peer"]), where]) + " |")
    return "\n".join(out)


def algorithm_page(spec: Any, rows: list[dict[str, Any]]) -> str:
    measured = (results_table(rows) if rows else
                "Nothing measured yet: no entry of `benchmarks/results.json` names this "
                "algorithm.")
    return "\n".join([
        f"# {spec.name}\n", f"**{spec.summary}.** Loop: {spec.loop}.\n",
        f"Train it: `helmsman train {spec.name} --env ENV`; every flag: "
        f"`helmsman train {spec.name} --help` "
        f"([CLI reference](../cli.md#helmsman-train-{spec.name})).\n",
        "## What it is\n", module_doc(spec) + "\n",
        "## Defaults\n", "The algorithm's own flags (the run and logging flags every algorithm "
        "shares are in the [CLI reference](../cli.md)):\n", defaults_table(spec) + "\n",
        "## Presets\n", presets_table(spec) + "\n",
        "## Measured\n", "From `benchmarks/results.json`; the log holds each one's per-seed "
        "values and caveats.\n", measured + "\n",
    ])


def algorithm_index(specs: dict[str, Any], rows: list[dict[str, Any]]) -> str:
    lines = ["# Algorithms\n", "One page per algorithm of the registry "
             "(`helmsman.algos.ALGORITHMS`), generated at build time.\n",
             "| algorithm | loop | what |", "| --- | --- | --- |"]
    lines += [f"| [{name}]({name}.md) | {spec.loop} | {cell(spec.summary)} |"
              for name, spec in specs.items()]
    lines += ["\n## Every measured result\n", results_table(rows, with_algo=True)]
    return "\n".join(lines) + "\n"


def algorithm_pages() -> dict[str, str]:
    """``{path in docs: Markdown}`` for the algorithms section."""
    from helmsman.algos import ALGORITHMS

    rows = results()["results"]
    pages = {"algorithms/index.md": algorithm_index(ALGORITHMS, rows)}
    for name, spec in ALGORITHMS.items():
        pages[f"algorithms/{name}.md"] = algorithm_page(
            spec, [r for r in rows if r["algo"] == name])
    return pages


# -- the seed's claims -----------------------------------------------------------------------------
def claims_table(claim_id: str) -> str:
    """The measurements of one of the seed's claims, one row each (env, seeds, budget): the
    table the concepts page shows where it writes ``<!-- claims: ID -->``."""
    claim = next((c for c in results()["claims"] if c["id"] == claim_id), None)
    if claim is None:
        raise KeyError(f"benchmarks/results.json has no claim {claim_id!r}")
    rows = [f"**The claim:** {claim['claim']}\n",
            "| env | seeds | budget | answer | the figures | command, date, machine |",
            "| --- | --- | --- | --- | --- | --- |"]
    for m in claim["measurements"]:
        rows.append("| " + " | ".join(cell(m[k]) for k in ("env", "seeds", "budget", "answer",
                                                            "figures"))
                    + f" | `{cell(m['command'])}`; {m['date']}; {cell(m['machine'])} |")
    return "\n".join(rows) + "\n"


def fill_claims(markdown: str) -> str:
    return re.sub(r"<!-- claims: ([a-z-]+) -->", lambda m: claims_table(m.group(1)), markdown)


# -- the benchmark log -----------------------------------------------------------------------------
def outside_links_plain(text: str) -> str:
    """Relative links of a file outside the site (to plots, scripts, other folders) as plain
    text: they resolve in the repository, not on the site."""
    text = re.sub(r"!\[([^\]]*)\]\((?!https?:)[^)]*\)", r"\1", text)
    text = re.sub(r"\[([^\]]+)\]\(RESULTS\.md(#[^)]*)?\)", r"[\1](results.md\2)", text)
    return re.sub(r"\[([^\]]+)\]\((?!https?:|results\.md|#)[^)]*\)", r"\1", text)


def benchmark_pages() -> dict[str, str]:
    bench = ROOT / "benchmarks"
    return {
        "benchmarks/index.md": outside_links_plain((bench / "README.md").read_text()),
        "benchmarks/results.md": outside_links_plain((bench / "RESULTS.md").read_text()),
    }


def generated_pages() -> dict[str, str]:
    return {**algorithm_pages(), "cli.md": cli_page(), **benchmark_pages()}
