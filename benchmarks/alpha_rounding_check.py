"""Is helmsman's SAC what it was at commit 668c283? SAC on an env under the sample-efficiency
protocol, with the temperature loss rounded as 668c283 wrote it: ``-(log_alpha * (log_prob +
target_entropy)).mean()`` per sample, where HEAD writes ``log_alpha * (entropy - target_entropy)``
(equal in exact arithmetic, a last-bit apart in float32). If nothing else changed, each
evaluation repeats 668c283's run of the same seed to the last digit (benchmarks/RESULTS.md,
"Is it a regression?"). The patch applies to this process only; the library is not changed.

    python -m benchmarks.alpha_rounding_check --seed 1 --root benchmarks/out/alpha_rounding
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
import tyro

import helmsman.algos.sac as sac
from benchmarks.common import run_main
from benchmarks.sample_efficiency import Job, run_job
from helmsman.maxent import optimizer_step


@dataclass(frozen=True)
class Args:
    seed: int = 1
    env: str = "Hopper-v5"
    steps: int = 100_000
    eval_every: int = 10_000
    root: str = "benchmarks/out/alpha_rounding"
    """Folder of the job folder (a resumable sample-efficiency job)."""


class _CaptureLogProb:
    """``actor`` as the library's actor loss sees it, keeping the per-sample log pi it draws."""

    def __init__(self, actor, store: dict[str, torch.Tensor]) -> None:  # noqa: ANN001
        self.actor, self.store = actor, store

    def dist(self, obs: torch.Tensor):  # noqa: ANN201
        dist = self.actor.dist(obs)
        draw = dist.rsample_latent

        def rsample_latent():  # noqa: ANN202
            latent, action, log_prob = draw()
            self.store["last"] = log_prob.detach()
            return latent, action, log_prob

        dist.rsample_latent = rsample_latent
        return dist


def patch_old_rounding() -> None:
    """SAC's temperature step with 668c283's form of the loss; the actor loss stays the library's
    (``maxent.actor_loss``), run on an actor that keeps the per-sample log pi it draws."""
    log_probs: dict[str, torch.Tensor] = {}
    library_actor_loss = sac.max_entropy_actor_loss

    def actor_loss(actor, obs, alpha, q_value):  # noqa: ANN001, ANN202
        return library_actor_loss(_CaptureLogProb(actor, log_probs), obs, alpha, q_value)

    def temperature_step(log_alpha, opt, entropy, target_entropy, info):  # noqa: ANN001, ANN202, ARG001
        if "alpha" in opt:
            loss = -(log_alpha * (log_probs["last"] + target_entropy)).mean()
            optimizer_step(opt["alpha"], loss)
            info["train/alpha_loss"] = loss.detach()

    sac.max_entropy_actor_loss = actor_loss
    sac.temperature_step = temperature_step


def main() -> None:
    args = tyro.cli(Args, description=__doc__, prog="python -m benchmarks.alpha_rounding_check")
    patch_old_rounding()  # in this process: run_job trains here, not in a worker
    print(run_job(Job("helmsman", "sac", args.env, args.seed), Path(args.root), args.steps, args.eval_every), flush=True)


if __name__ == "__main__":
    run_main(main)
