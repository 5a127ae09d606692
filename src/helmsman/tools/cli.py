"""The ``helmsman`` command.

::

    helmsman train sac --env Pendulum-v1 --steps 10000 --seed 0 --run-dir runs/pendulum-sac
    helmsman train --resume runs/pendulum-sac [--steps 20000]
    helmsman evaluate runs/pendulum-sac --episodes 10 [--json]
    helmsman study discretization --out reports/discretization [--quick]
    helmsman export runs/pendulum-sac --format onnx
    helmsman sweep sac --env Hopper-v5 --seeds 0-9 --grid lr=3e-4,1e-3 --steps 100000
    helmsman tune sac --env Pendulum-v1 --trials 20 --steps 10000
    helmsman report runs/ --out reports/runs
    helmsman demo
    helmsman check-env custom_envs:HelmsmanDrive-v0 --env-kwargs target=2.0 --render

Per-algorithm flags come from the algorithm's config dataclass (their docstrings are the
``--help`` text), in three sections: run, logging and the algorithm's own. Defaults are the env's
preset (``--preset auto``), then the flags you give.
"""

from __future__ import annotations

import ast
import inspect
import json
import re
import sys
import textwrap
import typing
from dataclasses import asdict, dataclass, fields, is_dataclass, make_dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal, cast

import tyro

from helmsman.errors import HelmsmanError
from helmsman.training.config import read_config_file

if TYPE_CHECKING:
    from helmsman.training.registry import AlgorithmSpec

USAGE = """usage: helmsman COMMAND ...

commands:
  train ALGO [FLAGS]        train an agent (algorithms: {algos}); 'helmsman train sac --help'
  train --resume RUN_DIR    continue a run from its last checkpoint
  evaluate RUN_DIR          evaluate a trained policy; 'helmsman evaluate --help'
  export RUN_DIR            export the policy to ONNX or TorchScript; 'helmsman export --help'
  enjoy RUN_DIR             watch the policy: returns per episode, or an MP4 with --video
  check-env ENV             the checks an env must pass before a long run; \
'helmsman check-env --help'
  sweep ALGO --env ENV      seeds x a grid of settings as Ray trials; 'helmsman sweep --help'
  tune ALGO --env ENV       search settings with Ray Tune (Optuna TPE, ASHA); \
'helmsman tune ALGO --help'
  report DIR [DIR ...]      curves, IQM and bootstrap CIs over run folders; 'helmsman report --help'
  study NAME --out DIR      measure one of the seed's claims; 'helmsman study --help' lists them
  demo                      the seed article's demo, then recomputed by helmsman's distributions
  --version                 the installed helmsman's version
"""


def _flag_value(argv: list[str], flag: str) -> str | None:
    """The value of ``--flag V`` or ``--flag=V`` in ``argv`` (the last one wins), else None."""
    value = None
    for i, arg in enumerate(argv):
        if arg == flag and i + 1 < len(argv):
            value = argv[i + 1]
        elif arg.startswith(flag + "="):
            value = arg.split("=", 1)[1]
    return value


def _train_usage() -> str:
    from helmsman.algos import ALGORITHMS

    width = max(map(len, ALGORITHMS))
    lines = "\n".join(f"  {name:<{width}}  {spec.summary}" for name, spec in ALGORITHMS.items())
    return ("usage: helmsman train ALGO [FLAGS]      train an agent; "
            "'helmsman train ALGO --help' lists its flags\n"
            "       helmsman train ALGO --config FILE [FLAGS]  settings from a TOML/JSON/YAML "
            "file; flags override it\n"
            "       helmsman train --resume RUN_DIR  continue a run from its last checkpoint\n\n"
            f"algorithms:\n{lines}\n")


def _renamed_flags(argv: list[str], renamed: dict[str, str]) -> list[str]:
    """``argv`` with the flags of renamed fields under their new names (and a note on stderr)."""
    flags = {f"--{old.replace('_', '-')}": f"--{new.replace('_', '-')}"
             for old, new in renamed.items()}
    out = []
    for arg in argv:
        flag, sep, value = arg.partition("=")
        if flag in flags:
            print(f"note: {flag} is now {flags[flag]}.", file=sys.stderr)
            arg = flags[flag] + sep + value
        out.append(arg)
    return out


def _alias_flags(argv: list[str], aliases: dict[str, Any]) -> list[str]:
    """``argv`` with the flags of old boolean fields now spelled as a value of another
    (``--anneal-lr`` -> ``--lr-schedule linear``, ``--no-anneal-lr`` -> ``constant``)."""
    flags = {}
    for old, (new, values) in aliases.items():
        for value, prefix in ((True, "--"), (False, "--no-")):
            if value in values:
                flag = prefix + old.replace("_", "-")
                flags[flag] = ["--" + new.replace("_", "-"), values[value]]
    return [part for arg in argv for part in flags.get(arg, [arg])]


def _foreign_flags(argv: list[str], spec: Any) -> None:
    """One sentence for a flag of another algorithm (``--recurrent`` on td3, ``--n-epochs`` on
    td3), where tyro would print a box of unrecognized options: it names the algorithms that take
    it. A misspelt flag is left to tyro, which suggests the nearest ones."""
    from helmsman.algos import ALGORITHMS
    from helmsman.training.config import RECURRENT_ALGORITHMS, RECURRENT_FIELDS

    own = {f.name for f in fields(spec.config)}
    owners: dict[str, list[str]] = {}  # every other algorithm's field, by the algorithms with it
    for algo, other in ALGORITHMS.items():
        for f in fields(other.config):
            if f.name not in own:
                owners.setdefault(f.name, []).append(algo)
    for token in argv:
        if not token.startswith("--"):
            continue
        name = token[2:].split("=", 1)[0].replace("-", "_")
        if name not in owners:  # --no-NAME of a boolean flag
            name = name.removeprefix("no_")
        if name not in owners:  # its own flag, or none at all (tyro suggests the nearest)
            continue
        flag = "--" + name.replace("_", "-")
        if name in RECURRENT_FIELDS and "recurrent" not in own:
            raise HelmsmanError(f"{flag} is a flag of recurrent policies, which {spec.name} does "
                                f"not have; train them with {RECURRENT_ALGORITHMS} (helmsman "
                                "train sac --recurrent lstm).")
        raise HelmsmanError(f"{flag} is a flag of {', '.join(owners[name])}, not of {spec.name}; "
                            f"helmsman train {spec.name} --help lists its flags.")


def _train(argv: list[str]) -> int:
    from helmsman.algos import get

    if not argv or argv[0] in ("-h", "--help"):
        print(_train_usage())
        return 0 if argv else 2
    if argv[0] == "--resume" or argv[0].startswith("--resume="):
        return _resume(argv)
    spec = get(argv[0])
    rest, file_values, origin = _config_file(argv[1:], spec)
    rest = _comma_lists(_renamed_flags(rest, dict(spec.config.renamed)), spec.config)
    rest = _alias_flags(rest, dict(spec.config.aliases))
    if "compile" in {f.name for f in fields(spec.config)}:
        from helmsman.training.compile_auto import compile_flags

        rest = compile_flags(rest)
    rest = _bare_pixels(rest)
    for name in spec.config.retired:
        if _flag_value(rest, f"--{name.replace('_', '-')}") is not None:
            spec.make_config(preset=None, **{name: None})  # the one-sentence refusal

    # The preset depends on the env, so both are read before the flags are parsed in full; a
    # flag wins over the file (both are taken out of the file's values either way).
    file_env, file_preset = file_values.pop("env", None), file_values.pop("preset", None)
    env = _flag_value(rest, "--env") or file_env or spec.config.env
    preset = _flag_value(rest, "--preset") or file_preset or "auto"
    defaults = spec.make_config(env, preset, **file_values)
    origin["preset"] = spec.preset_name(env, preset)
    train_args, default = _train_flags(spec, defaults, preset)
    _foreign_flags(rest, spec)
    args = tyro.cli(train_args, args=rest, default=default, prog=f"helmsman train {spec.name}")
    values = {k: v for section in (args.run, args.logging, args.algorithm)
              for k, v in asdict(section).items()}
    cfg = replace(defaults, **{k: v for k, v in values.items() if k not in ("config", "preset")})
    _check_env_kwargs(cfg.env_kwargs)
    return _run_training(spec, cfg, resume=False, origin=origin)


def _bare_pixels(argv: list[str]) -> list[str]:
    """``argv`` with a bare ``--pixels`` (no value after it) as ``--pixels on``."""
    out: list[str] = []
    for i, arg in enumerate(argv):
        out.append(arg)
        nxt = argv[i + 1] if i + 1 < len(argv) else "-"
        if arg == "--pixels" and nxt.startswith("-"):
            out.append("on")
    return out


def _comma_lists(argv: list[str], cls: type) -> list[str]:
    """``argv`` with ``--hidden 256,256`` (or ``--hidden=256,256``) as ``--hidden 256 256``: the
    integer-list flags (the widths) take commas as well as spaces."""
    hints = typing.get_type_hints(cls)
    flags = {"--" + f.name.replace("_", "-") for f in fields(cls)
             if hints[f.name] == tuple[int, ...]}
    out: list[str] = []
    after = False
    for arg in argv:
        name, eq, value = arg.partition("=")
        if name in flags and eq and "," in value:
            out += [name, *(p for p in value.split(",") if p)]
        elif after and "," in arg and not arg.startswith("-"):
            out += [p for p in arg.split(",") if p]
        else:
            out.append(arg)
        after = arg in flags
    return out


def _check_env_kwargs(entries: tuple[str, ...]) -> None:
    """Refuse an ``--env-kwargs KEY=`` with nothing after the ``=`` (it would pass ``''``)."""
    for entry in entries:
        key, sep, value = entry.partition("=")
        if sep and not value.strip():
            raise HelmsmanError(
                f"--env-kwargs {entry!r} gives {key.strip()!r} no value; write "
                f"{key.strip()}=VALUE (or {key.strip()}=\"''\" for an empty string)."
            )


def _train_flags(spec: AlgorithmSpec, defaults: Any, preset: str) -> tuple[type, Any]:
    """The flags of ``helmsman train ALGO`` (a dataclass for tyro, and its default) in three
    ``--help`` sections by the class that declares each field: run (:class:`RunFields`), logging
    (the rest of :class:`RunSettings`) and the algorithm's own (its config's other fields)."""
    from helmsman.training.config import RunFields, RunSettings

    run_fields = {f.name for f in fields(RunFields)}
    shared = {f.name for f in fields(RunSettings)}
    names: dict[str, list[str]] = {"run": [], "logging": [], "algorithm": []}
    for f in fields(spec.config):
        section = "run" if f.name in run_fields else "logging" if f.name in shared else "algorithm"
        names[section].append(f.name)
    hints, docs = typing.get_type_hints(spec.config), _field_docs(spec.config)

    def flag(name: str) -> tuple[str, Any]:
        # A docstring that says its own default ("(default: runs/ENV-ALGO-sSEED)") shows it in
        # place of tyro's "(default: '')".
        doc = docs.get(name, "")
        own = re.search(r"\s*(\(default: [^)]*\))", doc)
        if own is None:
            return name, Annotated[hints[name], tyro.conf.arg(help=doc)]
        text = doc[:own.start()] + doc[own.end():]
        arg = tyro.conf.arg(help=text, help_behavior_hint=own.group(1))
        return name, Annotated[hints[name], arg]

    preset_help = (
        "Hyperparameter preset: 'auto' picks one by env id, 'none' keeps the plain defaults, "
        f"or one of {', '.join(spec.presets)}. Flags you give override it."
    )
    sources = [  # read before the flags are parsed (see _train); here for --help
        ("config", Annotated[str, tyro.conf.arg(
            metavar="FILE", help="Settings from a TOML, JSON or YAML file; flags override it.")]),
        ("preset", Annotated[str, tyro.conf.arg(help=preset_help)]),
    ]
    sections = {
        "run": ("The env, the budget, the run folder and the hardware "
                "(continue a run: helmsman train --resume RUN_DIR).", sources),
        "logging": ("Evaluation, metrics, checkpoints and trackers.", []),
        "algorithm": (spec.summary, []),
    }
    classes = {key: make_dataclass(f"{key.title()}Flags", [*extra, *map(flag, names[key])],
                                   frozen=True)
               for key, (_, extra) in sections.items()}
    train_args = make_dataclass("TrainArgs", [
        (key, Annotated[classes[key], tyro.conf.OmitArgPrefixes, tyro.conf.arg(help=text)])
        for key, (text, _) in sections.items()
    ], frozen=True)
    values = {"config": "", "preset": preset, **asdict(defaults)}
    default = train_args(**{key: cls(**{f.name: values[f.name] for f in fields(cls)})
                            for key, cls in classes.items()})
    return train_args, default


def _field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of a dataclass and its dataclass bases (a subclass's wins),
    each on one line: the ``--help`` text tyro would show for the class itself."""
    docs: dict[str, str] = {}
    node: Any  # an AnnAssign and its docstring's Expr where _is_field_doc says so
    after: Any
    for klass in reversed(cls.__mro__):
        if not is_dataclass(klass):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass))).body[0]
            body = cast(ast.ClassDef, tree).body
        except (OSError, TypeError, SyntaxError, IndexError, AttributeError):
            # no source (a frozen app, a class built at run time): tyro shows no help either
            continue
        for node, after in zip(body, body[1:], strict=False):
            if _is_field_doc(node, after):
                docs[node.target.id] = " ".join(after.value.value.split())
    return docs


def _is_field_doc(node: ast.stmt, after: ast.stmt) -> bool:
    """Whether ``after`` is the docstring of the annotated field ``node``."""
    return (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
            and isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant)
            and isinstance(after.value.value, str))


def _joined_docs(cls: type) -> type:
    """``cls`` (a dataclass of flags) with each field's docstring as its ``--help`` text on one
    line: tyro keeps a docstring's line breaks, which here only wrap the source."""
    hints = typing.get_type_hints(cls, globalns=globals(), include_extras=True)
    for name, doc in _field_docs(cls).items():
        cls.__annotations__[name] = Annotated[hints[name], tyro.conf.arg(help=doc)]
    return cls


def _config_file(argv: list[str],
                 spec: AlgorithmSpec) -> tuple[list[str], dict[str, Any], dict[str, Any]]:
    """``argv`` without ``--config FILE``, the file's settings (TOML, JSON, or YAML with PyYAML) and
    the origin to record: the file's path and text. Flags given beside it override it."""
    path = _flag_value(argv, "--config")
    if path is None:
        return argv, {}, {}
    rest, skip = [], False
    for i, arg in enumerate(argv):
        if skip:
            skip = False
        elif arg == "--config":
            skip = i + 1 < len(argv)
        elif not arg.startswith("--config="):
            rest.append(arg)
    values = read_config_file(path)
    algo = values.pop("algo", spec.name)
    if algo != spec.name:
        raise HelmsmanError(f"the config file {path!r} is for {algo!r}, not {spec.name!r}; "
                            f"run 'helmsman train {algo}'.")
    values = {k.replace("-", "_"): tuple(v) if isinstance(v, list) else v
              for k, v in values.items()}
    return rest, values, {"config_file": {"path": str(path), "content": Path(path).read_text()}}


OWN = "(default: the run's own)"
"""The ``--help`` default of a resume flag that keeps the run's own value."""


def _resume(argv: list[str]) -> int:
    from helmsman.algos import ALGORITHMS
    from helmsman.training.envs import EnvRef, require_trusted
    from helmsman.training.networks import require_trusted_encoder
    from helmsman.training.runs import RunDir, read_config

    @_joined_docs
    @dataclass(frozen=True)
    class ResumeArgs:
        resume: str
        """Run folder to continue from its last checkpoint."""
        steps: Annotated[int | None, tyro.conf.arg(metavar="INT", help_behavior_hint=OWN)] = None
        """New total of env steps."""
        progress: bool = True
        """Show a live progress bar."""
        track: Annotated[str | None, tyro.conf.arg(metavar="STR", help_behavior_hint=OWN)] = None
        """Trackers from here on (wandb, mlflow, wandb,mlflow; '' for none); a tracker the run
        had logs on into its own run."""
        env_snapshot: bool = True
        """Restore the envs mid-episode from last.pt (a pickle: --no-env-snapshot for a run you
        do not trust starts fresh episodes instead)."""
        trust_env_code: bool = False
        """Import and call the env code the run's config names (an env factory, a module:EnvId's
        module, an env spec's entry point): a run folder from elsewhere can name any code."""
        env: str | None = None
        """The run's module:EnvId given again, which trusts that module (and only it)."""
        keep_checkpoints: Annotated[int | None, tyro.conf.arg(metavar="INT",
                                                              help_behavior_hint=OWN)] = None
        """Keep the policy of the newest N steps of a history (0: none)."""
        stop_return: Annotated[str | None, tyro.conf.arg(metavar="R",
                                                         help_behavior_hint=OWN)] = None
        """Stop at the first evaluation whose mean return reaches R ('none': no such rule)."""
        stop_success: Annotated[str | None, tyro.conf.arg(metavar="S",
                                                          help_behavior_hint=OWN)] = None
        """Stop at the first evaluation whose success rate reaches S ('none': no such rule)."""
        stop_no_improvement: Annotated[int | None, tyro.conf.arg(metavar="STEPS",
                                                                 help_behavior_hint=OWN)] = None
        """Stop when the best evaluation is STEPS env steps old (0: no such rule)."""

    args = tyro.cli(ResumeArgs, args=argv, prog="helmsman train")
    algo, _ = read_config(args.resume)
    if algo not in ALGORITHMS:
        raise HelmsmanError(f"{args.resume!r} is a run of unknown algorithm {algo!r}.")
    spec = ALGORITHMS[algo]
    overrides: dict = {"progress": args.progress}
    if args.steps is not None:
        overrides["steps"] = args.steps
    if args.track is not None:
        overrides["track"] = args.track
    overrides.update(_run_control(args))
    cfg = spec.config_from_run(args.resume, **overrides)
    require_trusted(EnvRef.of(cfg), str(RunDir(args.resume).config), _trust(args))
    require_trusted_encoder(cfg, str(RunDir(args.resume).config), _trust(args))
    return _run_training(spec, cfg, resume=True, env_snapshot=args.env_snapshot)


def _run_control(args: Any) -> dict[str, Any]:
    """The history and stop-rule settings a resume gives (``none`` drops a threshold rule)."""
    found: dict[str, Any] = {}
    for name in ("keep_checkpoints", "stop_no_improvement"):
        if getattr(args, name) is not None:
            found[name] = getattr(args, name)
    for name in ("stop_return", "stop_success"):
        text = getattr(args, name)
        if text is None:
            continue
        if text.strip().lower() == "none":
            found[name] = None
            continue
        try:
            found[name] = float(text)
        except ValueError:
            flag = "--" + name.replace("_", "-")
            raise HelmsmanError(f"{flag} takes a number or 'none', not {text!r}.") from None
    return found


def _trust(args: Any) -> bool | str:
    """What a command's --trust-env-code and --env say of the env code a run folder names
    (:data:`helmsman.training.envs.Trust`)."""
    return True if args.trust_env_code else (args.env or False)


def _run_training(spec: AlgorithmSpec, cfg: Any, resume: bool, env_snapshot: bool = True,
                  origin: dict[str, Any] | None = None) -> int:
    result = spec.train(cfg, resume=resume, env_snapshot=env_snapshot, origin=origin)
    if result.stop_reason is not None:  # a stop rule: the run did what it was asked
        print(
            f"Stopped at step {result.step:,} of {cfg.steps:,}: {result.stop_reason}; checkpoint "
            f"written to {result.run_dir}/checkpoints/last.pt.\n"
            f"Resume with: helmsman train --resume {result.run_dir}"
        )
        return 0
    if result.interrupted:
        print(
            f"Stopped at step {result.step:,} of {cfg.steps:,}; checkpoint written to "
            f"{result.run_dir}/checkpoints/last.pt.\n"
            f"Resume with: helmsman train --resume {result.run_dir}",
            file=sys.stderr,
        )
        return 130
    summary = f"Trained {cfg.env} for {result.step:,} steps; run folder {result.run_dir}"
    if result.last_eval is not None:
        e = result.last_eval
        summary += (f"; final evaluation {e['mean_return']:.1f} +- {e['std_return']:.1f} "
                    f"over {e['episodes']} episodes")
    print(summary + ".")
    return 0


@_joined_docs
@dataclass(frozen=True)
class EvaluateArgs:
    run_dir: tyro.conf.Positional[str]
    """Run folder (or a checkpoint file) to evaluate."""
    episodes: int = 10
    """Episodes to run."""
    seed: int = 0
    """Episode i starts from env.reset(seed=seed + i)."""
    checkpoint: str = "best"
    """Which checkpoint of a run folder: best (falls back to last when absent), last, or step-K
    of its history (--keep-checkpoints)."""
    stochastic: bool = False
    """Sample actions instead of taking the deterministic mode."""
    json: bool = False
    """Print one JSON object instead of a sentence."""
    action_filter: str | None = None
    """Evaluate with this deployment filter instead of the run's (lowpass:ALPHA,
    ratelimit:MAX_DELTA, 'none')."""
    trust_env_code: bool = False
    """Import and call the env code the run's config names (an env factory, a module:EnvId's
    module, an env spec's entry point): a run folder from elsewhere can name any code."""
    env: str | None = None
    """The run's module:EnvId given again, which trusts that module (and only it)."""


def _evaluate(argv: list[str]) -> int:
    from helmsman.api import load

    args = tyro.cli(EvaluateArgs, args=argv, prog="helmsman evaluate")
    run = load(args.run_dir, args.checkpoint, trust_env_code=_trust(args))
    from helmsman.core.filters import with_filter

    run.env = with_filter(run.env, args.action_filter)
    result = run.evaluate(args.episodes, args.seed, deterministic=not args.stochastic)
    result.update({"algo": run.algo, "env_id": run.env_id, "step": run.step})
    if args.json:
        print(json.dumps(result))
    else:
        print(
            f"{run.algo.upper()} on {run.env_id} (step {run.step:,}): "
            f"return {result['mean_return']:.2f} "
            f"+- {result['std_return']:.2f} over {args.episodes} episodes"
            + (f", success rate {result['success_rate']:.2f}" if "success_rate" in result else "")
        )
        if "action_jerk" in result:
            print(f"smoothness: mean |a_t - a_t-1| {result['action_jerk']:.3g} on the [-1, 1] "
                  f"scale, sign flips at {result['sign_flip_rate']:.1%} of steps, "
                  f"{result['high_freq_power']:.1%} of the action's spectral power above a "
                  "quarter of Nyquist")
    return 0


def _demo(argv: list[str]) -> int:
    from helmsman.tools.demo import run_demo

    if argv:
        raise HelmsmanError(f"'helmsman demo' takes no arguments, got {' '.join(argv)!r}.")
    print(run_demo())
    return 0


@_joined_docs
@dataclass(frozen=True)
class ExportArgs:
    run_dir: tyro.conf.Positional[str]
    """Run folder (or a checkpoint file) whose deterministic policy to export."""
    format: Literal["onnx", "torchscript"] = "onnx"
    """onnx (onnxruntime, TensorRT, ...) or torchscript (LibTorch)."""
    out: str | None = None
    """Output file (default: RUN_DIR/export/policy.onnx or .pt); the contract NAME.json goes
    beside it."""
    checkpoint: str = "best"
    """Which checkpoint of a run folder: best (falls back to last when absent), last, or step-K
    of its history (--keep-checkpoints)."""
    action_filter: str | None = None
    """Put this deployment filter in the graph (lowpass:ALPHA, ratelimit:MAX_DELTA; inputs obs,
    prev_action, episode_start) or 'none' for the bare policy (default: the run's own)."""
    trust_env_code: bool = False
    """Import the observation encoder the run's config names (--encoder): a run folder from
    elsewhere can name any code."""


def _export(argv: list[str]) -> int:
    from helmsman.tools.export import describe, export_policy

    args = tyro.cli(ExportArgs, args=argv, prog="helmsman export")
    result = export_policy(args.run_dir, args.format, args.out, args.checkpoint,
                           action_filter=args.action_filter, trust_env_code=args.trust_env_code)
    print(describe(result))
    if not result.ok:
        print(f"error: the exported {args.format} file does not match the Python policy; "
              "do not deploy it.", file=sys.stderr)
        return 1
    return 0


@_joined_docs
@dataclass(frozen=True)
class EnjoyArgs:
    run_dir: tyro.conf.Positional[str]
    """Run folder (or a checkpoint file) whose deterministic policy to watch."""
    episodes: int = 1
    """Episodes to run."""
    video: str | None = None
    """Write the episodes' frames to this MP4 file (MuJoCo renders with MUJOCO_GL=egl unless
    set)."""
    seed: int = 0
    """Episode i starts from env.reset(seed=seed + i)."""
    checkpoint: str = "best"
    """Which checkpoint of a run folder: best (falls back to last when absent), last, or step-K
    of its history (--keep-checkpoints)."""
    fps: float | None = None
    """Frames per second of the video (default: the env's render_fps, real time for MuJoCo)."""
    action_filter: str | None = None
    """Watch with this deployment filter instead of the run's (lowpass:ALPHA,
    ratelimit:MAX_DELTA, 'none')."""
    trust_env_code: bool = False
    """Import and call the env code the run's config names (an env factory, a module:EnvId's
    module, an env spec's entry point): a run folder from elsewhere can name any code."""
    env: str | None = None
    """The run's module:EnvId given again, which trusts that module (and only it)."""


def _enjoy(argv: list[str]) -> int:
    from helmsman.tools.enjoy import describe, enjoy

    args = tyro.cli(EnjoyArgs, args=argv, prog="helmsman enjoy")
    result = enjoy(args.run_dir, args.episodes, args.video, args.seed, args.checkpoint, args.fps,
                   args.action_filter, _trust(args))
    print(describe(result))
    return 0


@_joined_docs
@dataclass(frozen=True)
class SweepArgs:
    algo: tyro.conf.Positional[str]
    """Algorithm to sweep."""
    env: str
    """Gymnasium environment id."""
    seeds: str = "0-4"
    """Seeds of every setting: a range (0-9), a list (0,3,5) or both (0-4,10)."""
    grid: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = ()
    """KEY=V1,V2,... config values to sweep (repeat for a product of several); lr sets every
    learning rate."""
    set: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = ()
    """KEY=VALUE config value of every trial (repeatable), read as the field's type:
    hidden=64x64."""
    steps: int | None = None
    """Env steps of every trial (default: the preset's, then the config's)."""
    preset: str = "auto"
    """Hyperparameter preset of every trial, as in 'helmsman train' ('none': plain defaults)."""
    out: str | None = None
    """Sweep folder (default: sweeps/ENV-ALGO); run again with the same command to resume."""
    address: str | None = None
    """Join this Ray cluster (e.g. auto or ray://head:10001) instead of starting a local Ray."""
    cpus_per_trial: float = 1.0
    """CPUs Ray reserves per trial (also its torch threads)."""
    gpus_per_trial: float = 0.0
    """GPUs Ray reserves per trial (0: trials run on the CPU)."""
    max_retries: int = 1
    """Retries of a failed trial before it is left failed."""
    trust_snapshots: bool = False
    """Resume unfinished trials mid-episode from the env snapshots (pickles) in their last.pt;
    without it they resume with fresh episodes and no pickle is loaded."""


def _sweep(argv: list[str]) -> int:
    from helmsman.tools.parsing import parse_assignment, split_values
    from helmsman.tools.sweep import SweepSettings, sweep

    args = tyro.cli(SweepArgs, args=argv, prog="helmsman sweep")
    grid: dict[str, list[str]] = {}
    for text in args.grid:
        key, values = parse_assignment(text, "--grid")
        if key in grid:
            raise HelmsmanError(f"--grid {key} is given twice; list all its values in one --grid.")
        grid[key] = split_values(values)
    fixed = dict(parse_assignment(text, "--set") for text in args.set)
    settings = SweepSettings(
        seeds=args.seeds, grid=grid, overrides=fixed, steps=args.steps,
        preset=None if args.preset == "none" else args.preset, out=args.out, address=args.address,
        cpus_per_trial=args.cpus_per_trial, gpus_per_trial=args.gpus_per_trial,
        max_retries=args.max_retries, trust_snapshots=args.trust_snapshots,
    )
    result = sweep(args.algo, args.env, settings)
    done = len(result.trials) - len(result.failed)
    print(f"{done} of {len(result.trials)} trials complete in {result.out}; "
          f"report with: helmsman report {result.out} --out {result.out}/report")
    if result.failed:
        more = ", ..." if len(result.failed) > 3 else ""
        print(f"error: {len(result.failed)} trial(s) did not complete "
              f"({', '.join(result.failed[:3])}{more}); their errors are in "
              f"{result.out}/sweep.json.", file=sys.stderr)
        return 1
    return 0


@_joined_docs
@dataclass(frozen=True)
class TuneArgs:
    algo: tyro.conf.Positional[str]
    """Algorithm to tune."""
    env: str
    """Gymnasium environment id (package.module:EnvId imports the module first)."""
    trials: int = 20
    """Trials to run, each proposed by TPE from the results so far."""
    space: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = ()
    """KEY=uniform:LOW:HIGH, loguniform:LOW:HIGH, int:LOW:HIGH, logint:LOW:HIGH or
    choice:A,B,... searched on top of the default space (replacing the entries it overlaps); lr
    sets every learning rate."""
    default_space: bool = True
    """Start from the algorithm's default space (--no-default-space: search only --space)."""
    set: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = ()
    """KEY=VALUE config value of every trial, read as the field's type (hidden=64x64); a fixed
    key leaves the default space."""
    metric: str = "eval/return"
    """Metric of metrics.csv that trials report after each checkpoint, that TPE optimizes and
    ASHA compares."""
    mode: Literal["max", "min"] = "max"
    """Whether a higher or a lower --metric is better."""
    steps: int | None = None
    """Env steps of every trial (default: the preset's, then the config's)."""
    seed: int = 0
    """Seed of every trial's training and of the TPE sampler."""
    concurrent: int | None = None
    """Trials at once, one CPU and one torch thread each (default: the cores other processes
    leave free; with --address, what the cluster holds)."""
    grace_period: int | None = None
    """Env steps before ASHA may stop a trial (default: steps / reduction_factor^2, at least
    eval_every)."""
    reduction_factor: float = 3.0
    """ASHA keeps the top 1/reduction_factor of the trials at each rung."""
    preset: str = "auto"
    """Hyperparameter preset of every trial, as in 'helmsman train' ('none': plain defaults)."""
    out: str | None = None
    """Tune folder (default: tunes/ENV-ALGO); the same command again reruns nothing of a finished
    tune and, with --trust-snapshots, resumes an interrupted one."""
    force: bool = False
    """Replace a tune with other settings in --out (deletes its trial folders, tune.json,
    best.toml, ray/)."""
    address: str | None = None
    """Join this Ray cluster (e.g. auto or ray://head:10001) instead of starting a local Ray."""
    gpus_per_trial: float = 0.0
    """GPUs Ray reserves per trial (0: trials run on the CPU)."""
    trust_snapshots: bool = False
    """Trust the pickles in --out: resume an interrupted tune from Ray Tune's own state (OUT/ray)
    and its trials mid-episode from the env snapshots in their last.pt; without it an interrupted
    tune is not resumed and no pickle is loaded."""


def _tune(argv: list[str]) -> int:
    from helmsman.tools.parsing import parse_assignment
    from helmsman.tools.tune import DEFAULT_SPACES, TuneSettings, tune

    description = ("Tune an algorithm's settings with Ray Tune: Optuna's TPE proposes each "
                   "trial, ASHA stops weak ones early; every trial is a run folder "
                   "OUT/trial-NNNN, OUT/best.toml the best "
                   "trial's settings for 'helmsman train ALGO --config OUT/best.toml'.")
    algo = argv[0] if argv and not argv[0].startswith("-") else None
    if algo in DEFAULT_SPACES:
        description += f" Default space for {algo}: " + " ".join(
            f"{k}={d.text()}" for k, d in DEFAULT_SPACES[algo].items()) + "."
    else:
        description += " 'helmsman tune ALGO --help' shows ALGO's default space."
    args = tyro.cli(TuneArgs, args=argv, prog="helmsman tune", description=description)
    space: dict[str, str] = {}
    for text in args.space:
        key, value = parse_assignment(text, "--space")
        if key in space:
            raise HelmsmanError(f"--space {key} is given twice; give it once.")
        space[key] = value
    fixed = dict(parse_assignment(text, "--set") for text in args.set)
    settings = TuneSettings(
        trials=args.trials, space=space, overrides=fixed, default_space=args.default_space,
        metric=args.metric, mode=args.mode, steps=args.steps, seed=args.seed,
        concurrent=args.concurrent, grace_period=args.grace_period,
        reduction_factor=args.reduction_factor,
        preset=None if args.preset == "none" else args.preset, out=args.out, address=args.address,
        gpus_per_trial=args.gpus_per_trial, force=args.force, trust_snapshots=args.trust_snapshots,
    )
    result = tune(args.algo, args.env, settings)
    if not result.finished:
        print(f"Interrupted; run the same command again with --trust-snapshots to resume the tune "
              f"in {result.out}.", file=sys.stderr)
        return 130
    if result.best is None:
        print(f"error: no trial completed; their errors are in {result.out}/tune.json.",
              file=sys.stderr)
        return 1
    return 0


@_joined_docs
@dataclass(frozen=True)
class ReportArgs:
    paths: tyro.conf.Positional[tuple[str, ...]]
    """Run folders or folders holding them (a sweep folder), searched recursively."""
    out: str
    """Folder for learning_curves.png, performance_profiles.png, report.md and report.json."""
    x: Literal["steps", "wall_time"] = "steps"
    """X axis of the learning curves: env steps or wall-clock seconds."""
    metric: str = "eval/return"
    """Metric of the curves and of the table (its last value per run)."""
    normalize: str | None = None
    """Reference scores that put envs on one scale, to aggregate methods over envs: each env's
    random-policy and expert score, inline as ENV=RANDOM:EXPERT pairs joined by commas
    (Pendulum-v1=-1200:-150) or a .json/.toml file mapping each env to [random, expert]."""
    reps: int = 10_000
    """Bootstrap resamples of the confidence intervals (rliable's default is 50000; the
    probability of improvement and the profiles' bands use at most 2000)."""
    seed: int = 0
    """Seed of the bootstrap (NumPy's global generator, which rliable draws from), so a report is
    reproducible."""
    confidence: float = 0.95
    """Coverage of the confidence intervals."""
    rliable: bool = False
    """Have rliable itself compute the statistics (pip install 'helmsman[stats]'); without it
    helmsman's implementation of rliable's estimators draws the same resamples and gives the
    same numbers, faster."""


def _report(argv: list[str]) -> int:
    from helmsman.tools.report import report
    from helmsman.tools.stats import Bootstrap

    args = tyro.cli(ReportArgs, args=argv, prog="helmsman report")
    boot = Bootstrap(args.reps, args.seed, args.confidence, args.rliable)
    result = report(args.paths, args.out, args.x, args.metric, boot=boot,
                    normalize=args.normalize)
    print(result.table)
    for heading, body in result.sections:
        if "|" in body:  # the tables (a figure's section is in report.md and the files below)
            print(f"\n{heading}:\n{body}")
    for note in result.notes:
        print(f"note: {note}", file=sys.stderr)
    print(f"Wrote {', '.join(str(f) for f in result.files)}.")
    return 0


@_joined_docs
@dataclass(frozen=True)
class CheckEnvArgs:
    env: tyro.conf.Positional[
        Annotated[str, tyro.conf.arg(metavar="ENV", help_behavior_hint="")]] = ""
    """Gymnasium env id; package.module:EnvId imports the module that registers it (you name it,
    so it runs, as in train)."""
    env_kwargs: tuple[str, ...] = ()
    """Keyword arguments of the env as key=value (values read as Python literals), as in train."""
    env_factory: str = ""
    """package.module:function returning the env, called instead of gym.make, as in train."""
    render: bool = False
    """Also check that render_mode='rgb_array' gives HxWx3 uint8 frames (for --video-every,
    enjoy --video; MuJoCo renders with MUJOCO_GL=egl unless set)."""
    steps: int = 300
    """Random steps to take (the determinism check replays up to 100 of them)."""
    seed: int = 0
    """Seed of the resets and of the random actions."""


def _check_env(argv: list[str]) -> int:
    from helmsman.tools.check_env import check_env, describe
    from helmsman.training.envs import EnvRef

    args = tyro.cli(CheckEnvArgs, args=argv, prog="helmsman check-env")
    if not (args.env or args.env_factory):
        raise HelmsmanError("check-env needs an env: give its id (helmsman check-env "
                            "Pendulum-v1) or --env-factory package.module:function.")
    _check_env_kwargs(args.env_kwargs)
    ref = EnvRef(args.env, args.env_kwargs, args.env_factory)
    report = check_env(ref, args.steps, args.seed, args.render)
    print(describe(report))
    if not report.ok:
        print(f"error: {len(report.failed)} of {len(report.findings)} checks failed for "
              f"{report.env_id}; fix what they say before a long run.", file=sys.stderr)
        return 1
    return 0


def _study(argv: list[str]) -> int:
    from helmsman import studies

    return studies.main(argv)


def os_error_message(exc: OSError) -> str:
    """One sentence for an operating-system error: what failed, on which path, and what to do."""
    import errno

    where = f" on {exc.filename!r}" if exc.filename else ""
    fixes: dict[int | None, str] = {
        errno.EACCES: "check the permissions of that path or choose another folder",
        errno.EPERM: "check the permissions of that path or choose another folder",
        errno.EROFS: "the file system is read-only; choose a folder on a writable one",
        errno.ENOTDIR: "a part of that path is a file, not a folder; choose another path",
        errno.EISDIR: "that path is a folder; give a file name",
        errno.ENOSPC: "the disk is full; free some space and try again",
        errno.EFBIG: "the file-size limit was reached (ulimit -f); raise it and try again",
        errno.ENOENT: "that path does not exist; check it",
    }
    fix = fixes.get(exc.errno, "check that path and try again")
    return f"{exc.strerror or type(exc).__name__}{where}; {fix}."


COMMANDS = {
    "train": _train, "evaluate": _evaluate, "study": _study, "export": _export, "enjoy": _enjoy,
    "sweep": _sweep, "tune": _tune, "report": _report, "demo": _demo, "check-env": _check_env,
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        return _command(argv)
    except HelmsmanError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:  # a folder that is a file, read-only, a full disk: the path and the fix
        print(f"error: {os_error_message(exc)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:  # while torch loads, before a training loop took over Ctrl-C, or a
        print("interrupted.", file=sys.stderr)  # second Ctrl-C
        return 130


def _command(argv: list[str]) -> int:
    """Run the command ``argv`` names (the usage, the version, or one of :data:`COMMANDS`)."""
    if not argv or argv[0] in ("-h", "--help"):
        from helmsman.algos import ALGORITHMS

        print(USAGE.format(algos=", ".join(ALGORITHMS)))
        return 0 if argv else 2
    if argv[0] in ("-V", "--version"):
        from helmsman import __version__

        print(f"helmsman {__version__}")
        return 0
    command, rest = argv[0], argv[1:]
    if command not in COMMANDS:
        print(f"error: unknown command {command!r}; choose one of {', '.join(COMMANDS)}.",
              file=sys.stderr)
        return 2
    return COMMANDS[command](rest)


if __name__ == "__main__":
    sys.exit(main())
