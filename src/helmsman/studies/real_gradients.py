"""Policy-gradient estimators at snapshots of real SAC training: score function against pathwise.

:mod:`helmsman.studies.gradient_variance` answers the seed's claim (the pathwise gradient
"slashes gradient variance by orders of magnitude") on synthetic objectives; this module asks
it of a real agent. From a run folder's ``config.json`` and a full-agent snapshot (a copy of
that moment's ``last.pt``: the agent's state dicts and the replay buffer) it rebuilds the SAC
agent through the algorithm's own ``build`` and loads the snapshot's ``agent`` into it, as
``--resume`` does, then estimates the gradient with respect to **all** the actor's parameters
``theta`` of

    ``J(theta) = E_{s ~ replay} E_{a ~ pi_theta(.|s)} [Q(s, a)]``,  ``Q = min_i Q_i``

the minimum over the online critic ensemble, exactly the value SAC's actor loss reads
(:func:`helmsman.algos.sac.actor_objective`; the critics in eval mode, so DroQ's dropout is
off and ``Q`` is one fixed function). States are drawn uniformly with replacement from the
snapshot's replay buffer, as training samples them, and normalized as the networks read them.

The entropy term ``-alpha log pi`` of SAC's objective is left out on purpose: it is a known
function of ``theta`` and of the drawn ``u``, not a black-box signal, so any practical method
differentiates it directly; the estimators differ only in how they treat ``Q``, and the
seed's claim is about that part. (Its score-function estimate would also add a term of its own,
``-alpha log pi grad log pi``, whose variance says nothing about the critic.)

From a batch of ``B`` states with one action ``a_i = tanh(u_i)``, ``u_i = mu + sigma eps_i``,
each (``B = 256`` is SAC's training batch):

- ``pathwise``: ``grad_theta mean_i Q(s_i, tanh(mu_theta(s_i) + sigma_theta(s_i) eps_i))``;
- ``score``: ``mean_i Q(s_i, a_i) grad log pi(a_i|s_i)``, without a baseline. ``log pi`` is the
  squashed Gaussian's with the exact Jacobian, scored at the drawn ``u_i`` held fixed: its tanh
  term ``log(1 - tanh(u)^2)`` depends on ``u`` alone, so its gradient with respect to ``theta``
  is zero and only the Gaussian ``log N(u; mu, sigma)`` (with the log-std clamp) contributes;
- ``score-baseline``: ``mean_i (Q(s_i, a_i) - b(s_i)) grad log pi(a_i|s_i)`` with
  ``b(s) = mean_k Q(s, a_k)`` over ``K`` separate draws: independent of ``a_i``, so the
  estimator stays unbiased;
- ``score-loo``: the leave-one-out form over the ``K + 1`` actions of each state,
  ``mean_i mean_k (Q(s_i, a_ik) - mean_{j != k} Q(s_i, a_ij)) grad log pi(a_ik|s_i)``.

The four share their states and ``eps_i``; the two baselined ones also spend ``K`` more critic
evaluations per state than the others (the budget is ``B`` states, not ``B`` critic calls).
The "true" gradient is the pathwise one on ``true_states`` states (the whole buffer when it
is smaller) times ``true_actions`` actions each; both families are unbiased for it.

Every estimator is a sum over states of ``J_theta(s_i)^T c_i`` where ``J_theta(s)`` is the
Jacobian of the actor's raw head outputs ``(mu, log_std)`` and ``c_i`` a ``2A``-vector: the
``c_i`` come from autograd through the library's own :class:`SquashedGaussian` and critic, and
the pull-back ``J^T c`` of a whole repetition is one ``torch.func.vjp`` of the actor, batched
over repetitions and estimators with ``vmap`` (``K`` actions per state cost no actor work).

Per estimator and batch size, over ``reps`` independent repetitions: the total variance (the
trace of the covariance of one estimate), the mean cosine of one estimate to the true gradient
and the cosine of their mean, and two checks of unbiasedness: ``z``, the deviation of the mean
from the true gradient along the true gradient's direction in standard errors (the direction is
taken from one half of the true gradient's state groups and the comparison made with the other,
so it is N(0, 1) for an unbiased estimator), and ``err_ratio``, ``||mean - true||`` over the
size it would have from sampling alone (about 1 when unbiased).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch.func import functional_call, vjp, vmap

from helmsman.core.distributions import SquashedGaussian
from helmsman.core.nets import CriticEnsemble, SquashedGaussianActor
from helmsman.errors import HelmsmanError
from helmsman.studies import _report

ESTIMATORS = ("score", "score-baseline", "score-loo", "pathwise")
CHUNK_SAMPLES = 1 << 15  # critic evaluations per chunk: ~32 MB per hidden activation
GRAD_ELEMENTS = 1 << 23  # floats of per-repetition gradients held per chunk
TRUE_GROUPS = 16  # state groups of the true gradient: its standard error from their spread


# -- the snapshot's networks ----------------------------------------------------------------------
@dataclass
class Probe:
    """A snapshot's actor and critic as the measurement reads them, and its replay states."""

    actor: SquashedGaussianActor
    """The policy (eval mode)."""
    critic: CriticEnsemble
    """The online critic ensemble (eval mode)."""
    states: torch.Tensor
    """``[N, obs_dim]``: the replay buffer's observations, normalized as the networks read them."""
    params: dict[str, torch.Tensor]
    """The actor's parameters by name (detached): the gradient's coordinates, in this order."""

    @property
    def size(self) -> int:
        """Number of actor parameters ``P``."""
        return sum(p.numel() for p in self.params.values())

    def dist(self, mean: torch.Tensor, log_std: torch.Tensor) -> SquashedGaussian:
        """The actor's distribution at raw head outputs ``mean, log_std: [..., A]`` (what
        ``actor.dist`` builds from them: its Jacobian form and log-std clamp)."""
        a = self.actor
        return SquashedGaussian(mean, log_std, -1.0, 1.0, a.jacobian, a.log_std_min, a.log_std_max)

    def q(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``min_i Q_i(s, a)``, ``[..., obs_dim], [..., A] -> [...]``, as SAC's actor loss reads
        it (the critic's parameters detached, gradients reaching the action)."""
        lead = action.shape[:-1]
        obs = obs.expand(*lead, obs.shape[-1]).reshape(-1, obs.shape[-1])
        q = self.critic(obs, action.reshape(-1, action.shape[-1]), detach=True).min(0).values
        return q.reshape(lead)

    def outputs(self, params: dict[str, torch.Tensor], obs: torch.Tensor) -> torch.Tensor:
        """The actor's raw ``(mean, log_std)`` as one ``[..., 2A]`` tensor, under ``params``."""
        return torch.cat(functional_call(self.actor, params, (obs,)), -1)

    def flat_grad(self, grads: dict[str, torch.Tensor], lead: int) -> torch.Tensor:
        """A gradient dict with ``lead`` leading batch dims flattened into ``[..., P]``."""
        return torch.cat([grads[n].flatten(lead) for n in self.params], -1)


def load_probe(run_dir: Path, snapshot: Path) -> tuple[Probe, dict[str, Any]]:
    """The SAC agent of ``snapshot`` rebuilt from ``run_dir``'s ``config.json`` (as ``--resume``
    rebuilds it), and what the result records of the snapshot (env, step, buffer size, alpha)."""
    from helmsman.algos import get
    from helmsman.training.checkpoints import load_checkpoint
    from helmsman.training.registry import action_bounds
    from helmsman.training.runs import read_config

    algo, _ = read_config(run_dir)
    if algo != "sac":
        raise HelmsmanError(f"{str(run_dir)!r} is a {algo!r} run; the gradient measurement "
                            "reads SAC runs only (its min over twin critics); pass a SAC run.")
    spec = get("sac")
    cfg = spec.config_from_run(run_dir)
    if cfg.dist != "gaussian" or cfg.gsde or cfg.pixels != "off":
        raise HelmsmanError(f"{str(run_dir)!r} trains a {cfg.dist} policy (gsde={cfg.gsde}, "
                            f"pixels={cfg.pixels}); the measurement needs SAC's squashed Gaussian "
                            "on flat observations without gSDE.")
    ckpt = load_checkpoint(snapshot, algo="sac", env_id=cfg.env)
    buffer = ckpt.get("buffer")
    if not isinstance(buffer, dict) or "obs" not in buffer or int(buffer.get("size", 0)) < 1:
        raise HelmsmanError(f"{str(snapshot)!r} holds no replay buffer; pass a full-agent "
                            "snapshot (a copy of the run's last.pt), not a policy checkpoint.")
    low, high = action_bounds(ckpt)
    with torch.random.fork_rng(devices=[]):  # the caller's random streams stay untouched
        built = spec.build(cfg, ckpt["obs_dim"], ckpt["action_dim"], low, high,
                           torch.device("cpu"))
    agent = built.agent
    agent.load_state_dict(ckpt["agent"])
    agent.eval().requires_grad_(False)
    with torch.no_grad():
        states = agent.actor.obs_norm(buffer["obs"][: int(buffer["size"])].float())
    params = {n: p.detach() for n, p in agent.actor.named_parameters()}
    info = {"algo": "sac", "env": cfg.env, "step": int(ckpt["loop"]["step"]),
            "buffer_size": int(states.shape[0]), "obs_dim": int(ckpt["obs_dim"]),
            "action_dim": int(ckpt["action_dim"]), "alpha": math.exp(float(agent.log_alpha))}
    return Probe(agent.actor, agent.critic, states.contiguous(), params), info


# -- the estimators -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Draws:
    """One chunk of repetitions' random inputs."""

    states: torch.Tensor
    """``[r, B, obs_dim]``: each repetition's batch of states."""
    eps: torch.Tensor
    """``[r, B, A]``: the standard-normal draw of each state's action."""
    eps_base: torch.Tensor
    """``[r, B, K, A]``: the baseline's separate draws."""


def draw(probe: Probe, reps: int, batch: int, baseline_actions: int,
         generator: torch.Generator) -> Draws:
    """``reps`` repetitions of ``batch`` states (uniform with replacement, as
    :meth:`ReplayBuffer.sample <helmsman.core.buffers.ReplayBuffer.sample>` draws) and their
    action noise."""
    a = int(probe.actor.action_dim)
    idx = torch.randint(0, probe.states.shape[0], (reps, batch), generator=generator)
    eps = torch.randn(reps, batch, a, generator=generator)
    eps_base = torch.randn(reps, batch, baseline_actions, a, generator=generator)
    return Draws(probe.states[idx], eps, eps_base)


def cotangents(probe: Probe, d: Draws) -> torch.Tensor:
    """``[r, E, B, 2A]``: each state's ``c_i`` for every estimator of :data:`ESTIMATORS`, already
    divided by ``B``, with respect to the actor's raw ``(mean, log_std)``."""
    with torch.no_grad():
        mean, log_std = probe.actor(d.states)  # [r, B, A] each
    mean, log_std = mean.requires_grad_(True), log_std.requires_grad_(True)
    dist = probe.dist(mean, log_std)
    base = dist.base
    u = base.mean + base.std * d.eps  # [r, B, A]: the reparameterized draw SAC's loss takes
    q = probe.q(d.states, dist.squash(u))  # [r, B]
    pathwise = torch.cat(torch.autograd.grad(q.sum(), (mean, log_std)), -1)  # [r, B, 2A]

    k = d.eps_base.shape[-2]
    with torch.no_grad():
        u_all = torch.cat([u.unsqueeze(-2), base.mean.unsqueeze(-2)
                           + base.std.unsqueeze(-2) * d.eps_base], -2)  # [r, B, K+1, A]
        q_all = torch.cat([q.detach().unsqueeze(-1),
                           probe.q(d.states.unsqueeze(-2), dist.squash(u_all[..., 1:, :]))], -1)
    # grad log pi of every action, u held fixed (the tanh term then has no theta in it)
    m = mean.detach().unsqueeze(-2).expand_as(u_all).clone().requires_grad_(True)
    s = log_std.detach().unsqueeze(-2).expand_as(u_all).clone().requires_grad_(True)
    score = torch.cat(torch.autograd.grad(probe.dist(m, s).log_prob_latent(u_all).sum(), (m, s)),
                      -1)  # [r, B, K+1, 2A]
    q0 = q_all[..., 0]
    baseline = q_all[..., 1:].mean(-1)  # [r, B]: independent of a_i
    loo = q_all - (q_all.sum(-1, keepdim=True) - q_all) / k  # [r, B, K+1]
    parts = {
        "score": q0.unsqueeze(-1) * score[..., 0, :],
        "score-baseline": (q0 - baseline).unsqueeze(-1) * score[..., 0, :],
        "score-loo": (loo.unsqueeze(-1) * score).mean(-2),
        "pathwise": pathwise,
    }
    return torch.stack([parts[n] for n in ESTIMATORS], 1) / d.eps.shape[1]


def estimates(probe: Probe, d: Draws) -> torch.Tensor:
    """``[r, E, P]``: every repetition's estimate by every estimator, the pull-back
    ``sum_i J_theta(s_i)^T c_i`` of each repetition's cotangents through the actor."""
    cot = cotangents(probe, d)

    def one(states: torch.Tensor, c: torch.Tensor) -> torch.Tensor:  # [B, obs], [E, B, 2A]
        pull = vjp(lambda p: probe.outputs(p, states), probe.params)[1]
        return probe.flat_grad(vmap(pull)(c)[0], 1)  # [E, P]

    return vmap(one)(d.states, cot)


def draw_estimates(probe: Probe, batch: int, reps: int, baseline_actions: int,
                   generator: torch.Generator) -> Iterator[torch.Tensor]:
    """``reps`` estimates, yielded in chunks of ``[r, E, P]``, each chunk drawn just before it
    is computed, so that memory stays bounded whatever ``batch`` and ``reps`` are."""
    per_rep = batch * (baseline_actions + 1)
    chunk = max(1, min(CHUNK_SAMPLES // per_rep, GRAD_ELEMENTS // (len(ESTIMATORS) * probe.size)))
    for start in range(0, reps, chunk):
        yield estimates(probe, draw(probe, min(chunk, reps - start), batch, baseline_actions,
                                    generator))


# -- the true gradient ----------------------------------------------------------------------------
@dataclass(frozen=True)
class TrueGradient:
    """The pathwise gradient on many states times many actions, by state group."""

    groups: torch.Tensor
    """``[G, P]`` (float64): each state group's gradient."""
    sizes: torch.Tensor
    """``[G]``: states per group."""

    def mean(self, part: slice = slice(None)) -> torch.Tensor:
        """The size-weighted mean of the groups ``part``: ``[P]``."""
        w = self.sizes[part].double()
        return (w[:, None] * self.groups[part]).sum(0) / w.sum()

    def var_of_mean(self, part: slice = slice(None)) -> torch.Tensor:
        """Per-component variance of :meth:`mean` from the groups' spread: ``[P]`` (conservative
        when the groups hold the whole buffer: the states are then not a sample)."""
        g = self.groups[part]
        return g.var(0, correction=1) / g.shape[0]


def true_gradient(probe: Probe, n_states: int, n_actions: int,
                  generator: torch.Generator) -> TrueGradient:
    """The pathwise gradient of ``J`` on ``n_states`` buffer states (all of them when the buffer
    holds fewer; else drawn without replacement) times ``n_actions`` actions per state."""
    n = probe.states.shape[0]
    idx = torch.randperm(n, generator=generator)[: min(n, n_states)]
    groups, sizes = [], []
    for part in torch.tensor_split(idx, min(TRUE_GROUPS, idx.numel())):
        states = probe.states[part]  # [n_g, obs]
        with torch.no_grad():
            mean, log_std = probe.actor(states)
        mean, log_std = mean.requires_grad_(True), log_std.requires_grad_(True)
        c = torch.zeros(states.shape[0], 2 * mean.shape[-1])
        step = max(1, CHUNK_SAMPLES // states.shape[0])
        for start in range(0, n_actions, step):
            m = min(step, n_actions - start)
            eps = torch.randn(states.shape[0], m, mean.shape[-1], generator=generator)
            dist = probe.dist(mean, log_std)  # a graph per chunk: each backward frees its own
            u = dist.base.mean.unsqueeze(1) + dist.base.std.unsqueeze(1) * eps  # [n_g, m, A]
            q = probe.q(states.unsqueeze(1), dist.squash(u))
            c += torch.cat(torch.autograd.grad(q.sum(), (mean, log_std)), -1)
        c /= n_actions * states.shape[0]
        params = {k: v.clone().requires_grad_(True) for k, v in probe.params.items()}
        loss = (probe.outputs(params, states) * c).sum()  # its gradient: J^T c over the group
        grads = torch.autograd.grad(loss, list(params.values()))
        groups.append(torch.cat([g.flatten() for g in grads]).double())
        sizes.append(states.shape[0])
    return TrueGradient(torch.stack(groups), torch.tensor(sizes))


# -- statistics -----------------------------------------------------------------------------------
@dataclass
class Accumulator:
    """Running sums of one estimator's deviations from the true gradient (float64), so no
    repetition's estimate is kept."""

    true: torch.Tensor
    """``[P]``: the true gradient (the shift of the sums: their terms stay small)."""
    direction: torch.Tensor
    """``[P]``, unit: from the first half of the true gradient's groups (for ``z``)."""
    reps: int = 0
    s1: torch.Tensor = field(init=False)
    s2: torch.Tensor = field(init=False)
    cosines: list[float] = field(default_factory=list)
    projections: list[float] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.s1, self.s2 = torch.zeros_like(self.true), torch.zeros_like(self.true)

    def add(self, est: torch.Tensor) -> None:
        """Fold in estimates ``[r, P]``."""
        g = est.double()
        d = g - self.true
        self.s1 += d.sum(0)
        self.s2 += (d * d).sum(0)
        cos = (g @ self.true) / (g.norm(dim=1) * self.true.norm()).clamp_min(1e-300)
        self.cosines += cos.tolist()
        self.projections += (g @ self.direction).tolist()
        self.reps += g.shape[0]

    def summary(self, true: TrueGradient, half: slice) -> dict[str, float]:
        """Variance, cosines and the two unbiasedness checks (see the module docstring)."""
        r = self.reps
        var = float(((self.s2 - self.s1.square() / r) / (r - 1)).clamp_min(0.0).sum())
        mean = self.true + self.s1 / r
        cos_of_mean = float(mean @ self.true / (mean.norm() * self.true.norm()).clamp_min(1e-300))
        proj = torch.tensor(self.projections, dtype=torch.float64)
        other = true.groups[half] @ self.direction  # [G/2]
        se = math.sqrt(float(proj.var(correction=1)) / r
                       + float(other.var(correction=1)) / other.numel())
        z = (float(proj.mean()) - float(true.mean(half) @ self.direction)) / max(se, 1e-300)
        expected = math.sqrt(var / r + float(true.var_of_mean().sum()))
        return {"variance": var, "cos_mean": sum(self.cosines) / r, "cos_of_mean": cos_of_mean,
                "z": z, "err_ratio": float((self.s1 / r).norm()) / max(expected, 1e-300)}


def _row(probe: Probe, true: TrueGradient, batch: int, reps: int, baseline_actions: int,
         generator: torch.Generator) -> dict[str, Any]:
    """One batch size's statistics for every estimator, and the variance ratios to pathwise."""
    g = true.groups.shape[0] // 2
    first, second = slice(0, g), slice(g, None)
    t1 = true.mean(first)
    direction = t1 / t1.norm().clamp_min(1e-300)
    acc = {n: Accumulator(true.mean(), direction) for n in ESTIMATORS}
    for chunk in draw_estimates(probe, batch, reps, baseline_actions, generator):
        for e, name in enumerate(ESTIMATORS):
            acc[name].add(chunk[:, e])
    stats = {n: a.summary(true, second) for n, a in acc.items()}
    path = max(stats["pathwise"]["variance"], 1e-300)
    return {"batch": batch, "estimators": stats,
            "ratio_score": stats["score"]["variance"] / path,
            "ratio_baseline": stats["score-baseline"]["variance"] / path,
            "ratio_loo": stats["score-loo"]["variance"] / path}


@dataclass(frozen=True)
class Sizes:
    """The measurement's sizes, checked."""

    batches: tuple[int, ...]
    reps: int
    true_states: int
    true_actions: int
    baseline_actions: int

    def check(self) -> None:
        """One sentence for each size that cannot work."""
        if not self.batches or min(self.batches) < 1:
            raise HelmsmanError(f"batches {self.batches} must be positive batch sizes; "
                                "pass e.g. (16, 64, 256, 1024).")
        if self.reps < 2:
            raise HelmsmanError(f"reps={self.reps}: a variance needs at least 2 repetitions.")
        if self.true_states < 4 or self.true_actions < 1:
            raise HelmsmanError(f"true_states={self.true_states}, true_actions="
                                f"{self.true_actions}: the true gradient needs at least 4 states "
                                "(its standard error comes from their spread) and 1 action each.")
        if self.baseline_actions < 1:
            raise HelmsmanError(f"baseline_actions={self.baseline_actions}: the baseline needs at "
                                "least 1 separate action per state.")


def measure_snapshot(run_dir: Path | str, snapshot: Path | str,
                     batches: Sequence[int] = (16, 64, 256, 1024), reps: int = 200, seed: int = 0,
                     true_states: int = 8192, true_actions: int = 64,
                     baseline_actions: int = 16) -> dict[str, Any]:
    """Variance and cosine to the true gradient of the four estimators of :data:`ESTIMATORS` at
    one snapshot of a SAC run, for every batch size: a JSON-able dict, compact (no repetition's
    data). Its keys: ``algo, env, step, buffer_size, obs_dim, action_dim, alpha`` (of the
    snapshot), ``snapshot`` (its file name), ``params`` (``P``), ``reps, seed, true_states``
    (used), ``true_actions, baseline_actions``, ``true_norm``, ``true_rel_se``
    (``sqrt(tr Cov(true)) / ||true||``), ``log_std_mean`` (of the policy on the true states),
    ``seconds`` (wall), ``cpu_seconds`` (this process's CPU time: what a loaded machine does not
    inflate), ``true_seconds`` (loading and the true gradient, wall) and ``rows``: per batch size
    ``{batch, estimators: {name: {variance, cos_mean, cos_of_mean, z, err_ratio}}, ratio_score,
    ratio_baseline, ratio_loo}``.

    Each batch size draws from its own generator (``seed`` and ``B``), the true gradient from
    another, so adding a batch size leaves the others' numbers unchanged.
    """
    sizes = Sizes(tuple(int(b) for b in batches), reps, true_states, true_actions,
                  baseline_actions)
    sizes.check()
    start, cpu = time.perf_counter(), time.process_time()
    probe, info = load_probe(Path(run_dir), Path(snapshot))
    true = true_gradient(probe, true_states, true_actions,
                         torch.Generator().manual_seed(seed * 1_000_003))
    true_seconds = time.perf_counter() - start
    t = true.mean()
    rows = [_row(probe, true, b, reps, baseline_actions,
                 torch.Generator().manual_seed(seed * 1_000_003 + b)) for b in sizes.batches]
    with torch.no_grad():
        log_std = probe.dist(*probe.actor(probe.states[: true_states])).base.log_std
    return {**info, "snapshot": Path(snapshot).name, "params": probe.size, "reps": reps,
            "seed": seed, "true_states": int(true.sizes.sum()), "true_actions": true_actions,
            "baseline_actions": baseline_actions, "true_norm": float(t.norm()),
            "true_rel_se": math.sqrt(float(true.var_of_mean().sum())) / max(float(t.norm()),
                                                                            1e-300),
            "log_std_mean": float(log_std.mean()), "seconds": time.perf_counter() - start,
            "cpu_seconds": time.process_time() - cpu, "true_seconds": true_seconds, "rows": rows}


SIZES: dict[str, Any] = dict(batches=(16, 64, 256, 1024), reps=200)
"""The gradient study's measurement sizes (the rest at :func:`measure_snapshot`'s defaults)."""
QUICK_SIZES: dict[str, Any] = dict(batches=(16, 64), reps=20, true_states=256, true_actions=4)
"""The sizes of a ``--quick`` study."""
MEASURE_SEED = 0
"""The draws' seed of the measurements a training takes of its own snapshots."""


# -- the report -----------------------------------------------------------------------------------
HEADERS = ["env", "step", "B", *(f"var {n}" for n in ESTIMATORS), "score/path",
           "baseline/path", "loo/path", *(f"cos {n}" for n in ESTIMATORS), "cos mean path",
           "|g|", "max |z|"]


def table(rows: list[dict[str, Any]]) -> str:
    """A Markdown table of :func:`measure_snapshot` results: a line per (snapshot, batch size),
    each estimator's variance, its ratio to pathwise, the mean cosine of one estimate to the true
    gradient (and pathwise's cosine of the mean), ``||true||`` and the largest ``|z|`` of the
    score estimators."""
    body = []
    for result in rows:
        for row in result["rows"]:
            est = row["estimators"]
            body.append([
                result["env"], result["step"], row["batch"],
                *(est[n]["variance"] for n in ESTIMATORS),
                row["ratio_score"], row["ratio_baseline"], row["ratio_loo"],
                *(est[n]["cos_mean"] for n in ESTIMATORS), est["pathwise"]["cos_of_mean"],
                result["true_norm"], max(abs(est[n]["z"]) for n in ESTIMATORS[:3]),
            ])
    return _report.markdown_table(HEADERS, body)


__all__ = ["ESTIMATORS", "QUICK_SIZES", "SIZES", "Draws", "Probe", "cotangents", "draw",
           "estimates", "load_probe", "measure_snapshot", "table",
           "true_gradient"]
