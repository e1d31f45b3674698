"""Policy diagnostics of a trained actor on its evaluation split (the run's test split): does
the policy use the market, how sure it is, how much its decisions move with the input, and
what the stochastic policy it trained as earns beside the argmax policy it is judged by.

Per agent (one dict per population member; names, units and the settings are the same in
the Python API, ``done.json``, the tables and the dashboards):

- ``z_abs_eval``: mean |z| of the actor LSTM's output over the (bar, pair) cells of the
  split, all units (z in [-1, 1]). The training's ``z_abs``
  (:mod:`tradelab.experiments.trading.diagnostics`) is the same mean over the training
  rollouts' steps of the last epochs; this one is over the bars the argmax policy visits
  on the test split.
- ``entropy_eval``: the policy's entropy on the same cells, nats (uniform over the three
  actions: ln 3 = 1.0986). The training's ``entropy`` is the rollouts'.
- ``input_sensitivity``: mean per-cell Frobenius norm ||d log pi_t / dx_t||_F of the
  step Jacobian (the past state held at its value in the rollout:
  :func:`strategies.regularizers.step_local.step_local`), in log-probability per feature
  unit (the features are z-scores).
- ``ignores_market``: the share of cells whose argmax action changes when z is replaced by
  0 (the head then sees only the position one-hot): near 0, the agent does not use its
  LSTM, i.e. not the market.
- ``flip_rate``: the share of bars whose position differs from the previous bar's (the
  backtester's ``flip_rate`` of the argmax positions: the table's "test flip rate").
- ``noise_changed``: the share of cells whose argmax position changes when every feature
  gets N(0, sigma^2) noise (``DiagnosticsConfig.noise_sigma``, feature units, drawn from
  ``noise_seed``: the robustness suite's ``noise`` variant of the same sigma and seed,
  :func:`backtests.perturb.observation_variants`).
- ``shift_changed``: the same for the panel shifted by ``shift_minutes`` (+5: the 5-minute
  candles' shift), where the run's data has shifted panels (synthetic data, or a features
  folder holding ``1h_shift+5.npz``, as the shift sweep finds them:
  :func:`tradelab.experiments.trading.data.shifted_panels`); else None, with the reason
  under ``absent``.
- ``test_pnl``: the argmax policy's PnL (the tables' test PnL, Eq. 6 summed over pairs);
  ``test_pnl_sampled``: the mean PnL of ``samples`` rollouts of the sampled policy
  (``test_pnl_sampled_std``: their sample std), sample k drawing its actions by inverse
  CDF from the uniforms of ``numpy.random.default_rng([sample_seed, k])`` (one (pairs,)
  draw per bar; the same uniforms for every member of a population).

One pass over the bars computes all of it, every member and every variant in one network
call per bar: the argmax policy on a stacked panel of the split (unperturbed, noisy,
shifted: :func:`backtests.perturb.stack_variants`) and the argmax and the K sampled
policies on K + 1 copies of the split, each stack one trading env per member as
:func:`tradelab.population_policies.members_positions` steps them; the shares and the PnL
are the robustness suite's and the backtester's own
(:func:`backtests.perturb.suite_metrics`, :func:`backtests.engine.backtest_panel`).

See docs/experiments.md ("Policy diagnostics") and docs/result-files.md.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from backtests.stats import format_mean_std as _pm
from backtests.stats import mean_std

log = logging.getLogger(__name__)

SPLIT = "test"
KEY = "policy_diagnostics"            # its key in done.json, table1.json, the walk-forward's
NAMES: tuple[str, ...] = ("z_abs_eval", "entropy_eval", "input_sensitivity", "ignores_market",
                          "flip_rate", "noise_changed", "shift_changed", "test_pnl",
                          "test_pnl_sampled")
SHARE = "share of (bar, pair) cells of the test split"
UNITS: dict[str, str] = {
    "z_abs_eval": "mean |z| over cells and LSTM units (z in [-1, 1])",
    "entropy_eval": "nats (uniform over 3 actions: ln 3 = 1.0986)",
    "input_sensitivity": "mean ||d log pi / dx_t||_F per cell (log-probability per "
                         "z-score unit of the features)",
    "ignores_market": SHARE,
    "flip_rate": "share of bars (position changes / bars, the backtester's)",
    "noise_changed": SHARE,
    "shift_changed": SHARE,
    "test_pnl": "Eq. 6 PnL summed over pairs (the run's return reading)",
    "test_pnl_sampled": "Eq. 6 PnL summed over pairs (the run's return reading)",
}
# Names in the tables' headers and notes, and the unit each header states.
LABELS: dict[str, str] = {
    "z_abs_eval": "abs(z) eval", "entropy_eval": "entropy eval", "input_sensitivity":
    "abs(d log pi / dx)", "ignores_market": "ignores market", "flip_rate": "flip rate",
    "noise_changed": "noise changed", "shift_changed": "shift changed",
    "test_pnl": "test PnL argmax", "test_pnl_sampled": "test PnL sampled"}
SHORT_UNITS: dict[str, str] = {
    "z_abs_eval": "mean over units", "entropy_eval": "nats", "input_sensitivity":
    "per z-score unit", "ignores_market": "share of bars", "flip_rate": "share of bars",
    "noise_changed": "share of bars", "shift_changed": "share of bars", "test_pnl": "PnL",
    "test_pnl_sampled": "PnL"}
DIGITS: dict[str, int] = {"input_sensitivity": 4, "ignores_market": 4, "flip_rate": 4,
                          "noise_changed": 4, "shift_changed": 4}


@dataclass(frozen=True)
class DiagnosticsConfig:
    """The settings of the diagnostics (recorded with every result).

    Attributes:
        noise_sigma: std of the Gaussian noise added to every feature for
            ``noise_changed``, in feature units (z-scores).
        noise_seed: seed of that noise (the robustness suite's ``SuiteSpec.seed``).
        shift_minutes: the shift of the panel for ``shift_changed``, minutes.
        samples: K, rollouts of the sampled policy averaged in ``test_pnl_sampled``.
        sample_seed: seed of their uniforms (sample k: ``default_rng([sample_seed, k])``).
        chunk: bars per batch of the input-sensitivity backward passes (memory only).
    """

    noise_sigma: float = 0.1
    noise_seed: int = 0
    shift_minutes: int = 5
    samples: int = 10
    sample_seed: int = 0
    chunk: int = 512

    def __post_init__(self) -> None:
        if not (math.isfinite(self.noise_sigma) and self.noise_sigma >= 0):
            raise ValueError(f"noise_sigma must be a finite sigma >= 0, got {self.noise_sigma}")
        if self.samples < 1 or self.chunk < 1:
            raise ValueError(f"samples ({self.samples}) and chunk ({self.chunk}) must be >= 1")
        if not (self.shift_minutes != 0 and -59 <= self.shift_minutes <= 59):
            raise ValueError(f"shift_minutes must be in -59..59 and not 0, got "
                             f"{self.shift_minutes}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("chunk")                # changes no number
        return d


# ------------------------------------------------------------------ where the data is
def shifted_panel(data: dict, minutes: int = DiagnosticsConfig.shift_minutes):
    """The experiment's panel (a :class:`~tradelab.experiments.trading.data.DataSpec` as
    a dict) shifted by ``minutes``, normalised with the unshifted statistics
    (:func:`tradelab.experiments.trading.data.shifted_panels`), or a string: why the data
    has none (a features folder without the shifted panel)."""
    from tradelab.experiments.trading.data import shifted_panels

    try:
        return shifted_panels(data, [minutes])[minutes]
    except (FileNotFoundError, ValueError) as e:
        return f"no panel shifted by {minutes:+d} min in the run's data ({e})"


def folder_shifted_panel(folder: str | Path, timeframe: str = "1h",
                         minutes: int = DiagnosticsConfig.shift_minutes):
    """The panel shifted by ``minutes`` in a features folder (``tradelab data build
    --all-shifts``), or a string saying why there is none."""
    return shifted_panel({"kind": "features", "features": str(folder),
                          "timeframe": timeframe}, minutes)


# ------------------------------------------------------------------ the members
class _Members:
    """One step of P actors at once: a network alone (P = 1, its own ``forward_step``: the
    evaluation's numbers) or a :class:`strategies.stacked.StackedNet`."""

    def __init__(self, actors):
        import torch

        from strategies.networks import RecurrentNet
        from strategies.stacked import StackedNet

        self.single = actors if isinstance(actors, RecurrentNet) else None
        if self.single is not None:
            self.size, self.config, self.device = 1, actors.config, torch.device("cpu")
            self.hidden = actors.hidden_size
            self._mode = actors.training
            actors.eval()
            self.nets = [plain_actor(actors)]
        else:
            st = actors if isinstance(actors, StackedNet) else StackedNet(list(actors))
            self.stacked, self.size, self.config = st, st.size, st.config
            self.device, self.hidden = st.device, st.hidden_size
            self._mode = st.training
            st.eval()
            self.nets = [st.member(p).eval() for p in range(st.size)]

    def restore(self) -> None:
        (self.single or self.stacked).train(self._mode)

    def initial_state(self, n: int):
        import torch

        z = torch.zeros(self.size, n, self.hidden, device=self.device)
        return z, z.clone()

    def step(self, x, pos, state, start):
        """(P, C, ...) in, logits (P, C, A), z (P, C, H) and the new state out."""
        if self.single is None:
            return self.stacked.forward_step(x, pos, state, start)
        logits, z, (h, c) = self.single.forward_step(
            x[0], None if pos is None else pos[0], (state[0][0], state[1][0]), start[0])
        return logits[None], z[None], (h[None], c[None])


def plain_actor(net):
    """A plain :class:`strategies.networks.RecurrentNet` with ``net``'s weights (an
    accelerated subclass computes the same numbers without autograd through its inputs)."""
    from strategies.networks import RecurrentNet

    copy = RecurrentNet(net.config, net.out_dim)
    copy.load_state_dict(net.state_dict())
    return copy.eval()


@dataclass
class _Steps:
    """A stretch of the rollout in :class:`strategies.update.Minibatch`'s layout (what
    :func:`strategies.regularizers.step_local.step_local` reads)."""

    x: object        # (L, B, F)
    pos: object      # (L, B, Q) or None
    starts: object   # (L, B) bool
    actor_state: tuple   # (B, H) each, before the stretch's first step


class _Recorder:
    """The argmax copy's cells, a chunk of bars at a time: the sums behind ``z_abs_eval``,
    ``entropy_eval``, ``ignores_market`` and ``input_sensitivity`` per member, each
    computed on the whole chunk at once (the per-bar loop only records)."""

    def __init__(self, nets: list, chunk: int):
        self.nets, self.chunk = nets, chunk
        self.sums = {k: np.zeros(len(nets)) for k in ("z_abs", "entropy", "ignored",
                                                      "sensitivity")}
        self.rows: list[tuple] = []
        self.state: tuple | None = None

    def add(self, state_before, x, pos, start, z, logits, avail) -> None:
        """One bar: the state before it (h, c) each (P, B, H), its inputs x (P, B, F),
        pos (P, B, Q) or None, resets (P, B), outputs z (P, B, H), logits (P, B, A) and
        the (B,) bool of available cells."""
        if not self.rows:
            self.state = (state_before[0].cpu(), state_before[1].cpu())
        self.rows.append((x.cpu(), None if pos is None else pos.cpu(), start.cpu(), z.cpu(),
                          logits.cpu(), avail))
        if len(self.rows) >= self.chunk:
            self.flush()

    def flush(self) -> None:
        import torch

        from strategies.regularizers.step_local import (
            input_jacobian_columns,
            log_policy,
            step_local,
        )

        if not self.rows:
            return
        xs, ps, ss, zs, ls, av = zip(*self.rows, strict=True)
        x, s, z, lg = (torch.stack(v, 1) for v in (xs, ss, zs, ls))      # (P, L, B, .)
        pos = None if ps[0] is None else torch.stack(ps, 1)
        mask = torch.from_numpy(np.stack(av))                                  # (L, B)
        assert self.state is not None
        logp = torch.log_softmax(lg.double(), -1)
        self.sums["z_abs"] += (z.abs().double().mean(-1) * mask).sum((1, 2)).numpy()
        self.sums["entropy"] += (-(logp.exp() * logp).sum(-1) * mask).sum((1, 2)).numpy()
        acted = lg.argmax(-1)
        with torch.enable_grad():
            for p, net in enumerate(self.nets):
                pp = None if pos is None else pos[p]
                with torch.no_grad():
                    blind = net.head_out(torch.zeros_like(z[p]), pp).argmax(-1)
                self.sums["ignored"][p] += float(((blind != acted[p]) & mask).sum())
                steps = _Steps(x[p], pp, s[p], (self.state[0][p], self.state[1][p]))
                local = step_local(net, steps, z[p])
                jac = input_jacobian_columns(log_policy(net, local.z, pp), local.x,
                                             create_graph=False)           # (L, B, A, F)
                norms = jac.flatten(-2).norm(dim=-1)
                self.sums["sensitivity"][p] += float(norms[mask].double().sum())
        self.rows = []


# ------------------------------------------------------------------ the pass
def members_diagnostics(actors, adapter, panel, env=None, *, shifted=None,
                        config: DiagnosticsConfig = DiagnosticsConfig()) -> list[dict]:
    """Each member's diagnostics (module docstring) on the test split of ``panel``.

    Args:
        actors: one actor (:class:`strategies.networks.RecurrentNet`, a run alone), the
            members' actors (one network config), or a
            :class:`strategies.stacked.StackedNet` of them.
        adapter: their :class:`strategies.rollout.ObsAdapter`.
        panel: the whole :class:`~data_pipeline.panel.MarketPanel` the run trained on (the
            noise is drawn over it, as the robustness suite draws it).
        env: the :class:`~tradelab.envs.trading.EnvConfig` they trained in (cost model,
            gap rule, action semantics); None: the default.
        shifted: the panel shifted by ``config.shift_minutes`` (:func:`shifted_panel`), or
            a string (why there is none: ``shift_changed`` is None and the string is under
            ``absent``), or None (not looked for).
    Returns:
        One dict per member: :data:`NAMES`, ``test_pnl_sampled_std``, ``bars`` (available
        cells averaged over), ``split``, ``returns`` (the PnL's reading of Eq. 6),
        ``settings`` (:meth:`DiagnosticsConfig.to_dict`) and ``absent`` ({name: why}).
    """
    import torch

    from backtests.engine import backtest_panel
    from backtests.metrics import compute_metrics
    from backtests.perturb import SuiteSpec, observation_variants, stack_variants, suite_metrics
    from data_pipeline.timeframes import periods_per_year
    from tradelab.envs.trading import EnvConfig, TradingVectorEnv

    env = env or EnvConfig()
    costs = env.cost_model
    part = panel.split(SPLIT)
    if part.n_bars < 2:    # no backtest either (backtests.evaluation.evaluate_positions)
        why = f"the {SPLIT} split has {part.n_bars} bar(s)"
        size = actors.size if hasattr(actors, "size") else (
            1 if hasattr(actors, "forward_step") else len(actors))
        return [{"split": SPLIT, "bars": 0, **dict.fromkeys(NAMES), "returns": costs.returns,
                 "test_pnl_sampled_std": None, "settings": config.to_dict(),
                 "absent": dict.fromkeys(NAMES, why)} for _ in range(size)]
    absent: dict[str, str] = {}
    if isinstance(shifted, str):
        absent["shift_changed"] = shifted
        shifted = None
    elif shifted is None:
        absent["shift_changed"] = "no shifted panel was given"
    elif shifted.pairs != panel.pairs:
        absent["shift_changed"] = (f"the panel shifted by {config.shift_minutes:+d} min has "
                                   f"pairs {shifted.pairs}, the run's {panel.pairs}")
        shifted = None
    spec = SuiteSpec(noise=(config.noise_sigma,), dropout=(), delay=(), commission=(),
                     presets=(), shifts=(config.shift_minutes,) if shifted is not None else (),
                     seed=config.noise_seed)
    variants, shift_of = observation_variants(
        panel, spec, None if shifted is None else {config.shift_minutes: shifted})
    suite = stack_variants(variants, shift_of, (SPLIT,))
    k = config.samples
    copies = stack_variants({"argmax": panel, **{f"sample {i}": panel for i in range(k)}},
                            None, (SPLIT,))
    n_pairs = panel.n_pairs
    if copies.panel.n_bars != part.n_bars:  # its rows are the split's bars, one to one
        raise AssertionError("the stacked copies of the split do not keep its bars")

    began = time.perf_counter()
    members = _Members(actors)
    if panel.features.shape[2] != members.config.obs_dim:
        raise ValueError(f"the panel has {panel.features.shape[2]} features per bar but the "
                         f"networks expect {members.config.obs_dim}")
    config_all = replace(env, split="all")
    stacks = (suite.panel, copies.panel)
    envs = [[TradingVectorEnv.evaluation(st, split="all", config=config_all)
             for _ in range(members.size)] for st in stacks]
    widths = [st.n_pairs for st in stacks]
    lengths = [e[0].market.n_bars for e in envs]
    cols = (slice(0, widths[0]), slice(widths[0], None))
    dtype = np.float64 if config_all.fractional else np.int8
    positions = [[np.zeros((n, w), dtype) for _ in range(members.size)]
                 for n, w in zip(lengths, widths, strict=True)]
    steps = [[e.reset() for e in group] for group in envs]
    ref = slice(widths[0], widths[0] + n_pairs)          # the argmax copy's columns
    sampled = slice(widths[0] + n_pairs, widths[0] + widths[1])
    gens = [np.random.default_rng([config.sample_seed, i]) for i in range(k)]
    avail = copies.panel.available[:, :n_pairs]            # the split's own
    fkey, pkey = adapter.features_key, adapter.position_key
    dev, p_n = members.device, members.size
    rec = _Recorder(members.nets, config.chunk)
    state = members.initial_state(sum(widths))

    def batch(key: str, info: bool = False):
        arr = np.concatenate([np.stack([np.asarray(o[1 if info else 0][key]) for o in group])
                              for group in steps], axis=1)
        return torch.from_numpy(arr if info else arr.astype(np.float32, copy=False)).to(dev)

    try:
        with torch.no_grad():
            for t in range(max(lengths)):
                x = batch(fkey)
                pos = batch(pkey) if pkey is not None else None
                start = batch("episode_start", info=True)
                before = state
                logits, z, state = members.step(x, pos, state, start)
                actions = logits.argmax(-1).cpu().numpy()
                # the sampled copies: inverse CDF of the policy at uniforms of their own
                lg = logits[:, sampled].double().cpu().numpy().reshape(p_n, k, n_pairs, -1)
                prob = np.exp(lg - lg.max(-1, keepdims=True))
                cdf = np.cumsum(prob / prob.sum(-1, keepdims=True), -1)
                u = np.stack([g.random(n_pairs) for g in gens])          # (K, pairs)
                actions[:, sampled] = (u[None, :, :, None] > cdf[..., :-1]).sum(-1).reshape(
                    p_n, k * n_pairs)
                if t < lengths[1]:
                    pr = None if pos is None else pos[:, ref]
                    rec.add((before[0][:, ref], before[1][:, ref]), x[:, ref], pr,
                            start[:, ref], z[:, ref], logits[:, ref], avail[t])
                for g, group in enumerate(envs):
                    if t >= lengths[g]:
                        continue
                    for p, member_env in enumerate(group):
                        obs, _, _, _, info = member_env.step(actions[p, cols[g]])
                        positions[g][p][info["bar"] - member_env.market.offset,
                                        info["pair"]] = info["position"]
                        steps[g][p] = (obs, info)
        rec.flush()
    finally:
        members.restore()

    ppy = periods_per_year(panel.timeframe)
    cells = max(int(avail.sum()), 1)
    out = []
    for p in range(p_n):
        pos_all = positions[1][p]
        argmax = backtest_panel(panel, pos_all[:, :n_pairs], SPLIT, costs)
        overall = compute_metrics(argmax)["overall"]
        pnls = [backtest_panel(panel, pos_all[:, (1 + i) * n_pairs:(2 + i) * n_pairs],
                               SPLIT, costs).total for i in range(k)]
        changed = {r["kind"]: r["position_change"]
                   for r in suite_metrics(suite, positions[0][p], spec, costs, ppy)
                   if r["split"] == SPLIT and r["kind"] in ("noise", "shift")}
        d = {"split": SPLIT, "bars": int(avail.sum()),
             "z_abs_eval": rec.sums["z_abs"][p] / cells,
             "entropy_eval": rec.sums["entropy"][p] / cells,
             "input_sensitivity": rec.sums["sensitivity"][p] / cells,
             "ignores_market": rec.sums["ignored"][p] / cells,
             "flip_rate": overall.get("flip_rate"),
             "noise_changed": changed.get("noise"), "shift_changed": changed.get("shift"),
             "test_pnl": overall.get("total_pnl"),
             "test_pnl_sampled": float(np.mean(pnls)),
             "test_pnl_sampled_std": float(np.std(pnls, ddof=1)) if k > 1 else None,
             "returns": costs.returns, "settings": config.to_dict(), "absent": dict(absent)}
        out.append({key: _finite(v) for key, v in d.items()})
    log.info("policy diagnostics of %d member(s) on %d test bars x %d columns: %.1f s", p_n,
             part.n_bars, sum(widths), time.perf_counter() - began)
    return out


def agent_diagnostics(agent, panel, env=None, *, shifted=None,
                      config: DiagnosticsConfig = DiagnosticsConfig()) -> dict:
    """:func:`members_diagnostics` of one :class:`strategies.agent.RecurrentAgent`."""
    return members_diagnostics(agent.actor, agent.adapter, panel, env, shifted=shifted,
                               config=config)[0]


def _finite(v):
    if isinstance(v, float | np.floating):
        return float(v) if math.isfinite(float(v)) else None
    return v


# ------------------------------------------------------------------ the tables
def _value(summary: dict, name: str, returns: str | None):
    """One run's diagnostic from its ``done.json`` summary: ``test_pnl`` and ``flip_rate``
    are the summary's own (the table's test PnL and flip rate, on the table's reading);
    ``test_pnl_sampled`` only on the reading the diagnostics were computed on."""
    d = summary.get(KEY) or {}
    if name == "test_pnl":
        return summary.get("test_pnl") if d else None
    if name == "flip_rate":
        return (summary.get("test") or {}).get("flip_rate") if d else None
    if name == "test_pnl_sampled" and returns is not None and d.get("returns") != returns:
        return None
    return d.get(name)


def info(summaries: Sequence[dict], returns: str | None = None) -> dict:
    """What the tables record beside the values: the split, :data:`UNITS`, each
    column's header (with its setting and unit), digits, the settings and the reason each
    absent diagnostic is absent (the first run's that gives one)."""
    found = [s[KEY] for s in summaries if s.get(KEY)]
    absent: dict[str, str] = {}
    for d in found:
        for name, why in (d.get("absent") or {}).items():
            absent.setdefault(name, why)
    if returns is not None and any(d.get("returns") != returns for d in found):
        absent["test_pnl_sampled"] = (f"computed on {found[0].get('returns')} returns only "
                                      "(the table1.json of the experiment's own reading)")
    settings = found[0].get("settings") if found else None
    return {"split": SPLIT, "names": list(NAMES), "units": dict(UNITS),
            "columns": {n: _header(n, settings) for n in NAMES}, "labels": dict(LABELS),
            "digits": {n: DIGITS.get(n, 3) for n in NAMES}, "settings": settings,
            "runs_with_diagnostics": len(found), "absent": absent}


def add_to_table(table: dict, summaries: Sequence[dict], returns: str | None = None) -> dict:
    """Table I (:func:`backtests.table_one.table_one`) with each method's diagnostics:
    ``method[KEY]`` {name: mean/std across seeds}, each seed's under ``per_seed``, and
    ``table[KEY + "_info"]`` (:func:`info`). ``returns``: the table's reading (None: the
    runs' own)."""
    by_lam: dict[float, list[dict]] = {}
    for s in summaries:
        by_lam.setdefault(float(s["lam"]), []).append(s)
    for m in table["methods"]:
        runs = by_lam.get(float(m["lam"]), [])
        m[KEY] = {n: mean_std(_value(r, n, returns) for r in runs) for n in NAMES}
        for r in runs:
            seed = m.get("per_seed", {}).get(str(r["seed"]))
            if seed is not None:
                seed[KEY] = {n: _value(r, n, returns) for n in NAMES}
    table[KEY + "_info"] = info(summaries, returns)
    return table


def _header(name: str, settings: dict | None) -> str:
    """A column's header with its setting and unit, e.g. ``noise changed, sigma 0.1
    (share of bars)``: the same text in the Markdown tables and on the dashboards."""
    s = settings or {}
    extra = {"noise_changed": f", sigma {s['noise_sigma']:g}" if s else "",
             "shift_changed": f", {int(s['shift_minutes']):+d} min" if s else "",
             "test_pnl_sampled": f", K = {s['samples']}" if s else ""}.get(name, "")
    return f"{LABELS[name]}{extra} ({SHORT_UNITS[name]})"


def _note(meta: dict) -> str:
    s = meta.get("settings") or {}
    parts = [f"{LABELS[n]}: {UNITS[n]}" for n in NAMES]
    text = (f"Policy diagnostics of the argmax policy on the {meta.get('split', SPLIT)} "
            "split, mean ± sample std across seeds; " + "; ".join(parts) + ".")
    if s:
        text += (f" Noise: N(0, {s['noise_sigma']}^2) on every feature, seed "
                 f"{s['noise_seed']}; sampled policy: {s['samples']} rollouts, seed "
                 f"{s['sample_seed']}.")
    for name, why in (meta.get("absent") or {}).items():
        text += f" {LABELS.get(name, name)}: absent, {why}."
    return text


def diagnostics_markdown(table: dict) -> str:
    """The Markdown table of :func:`add_to_table`'s diagnostics, one row per method ('' if
    the table has none)."""
    meta = table.get(KEY + "_info")
    if not meta or not meta.get("runs_with_diagnostics"):
        return ""
    head = meta["columns"]
    lines = ["| method | seeds | " + " | ".join(head[n] for n in NAMES) + " |",
             "|---|---|" + "---|" * len(NAMES)]
    for m in table["methods"]:
        d = m.get(KEY, {})
        lines.append(f"| {m['method']} | {len(m['seeds'])} | " + " | ".join(
            _pm(d.get(n, {}), DIGITS.get(n, 3)) for n in NAMES) + " |")
    return "\n".join(["", *lines, "", _note(meta)]) + "\n"


def write_experiment_table(table: dict, root: str | Path, synthetic: bool = False,
                           name: str = "table1") -> tuple[Path, Path]:
    """``root/<name>.json`` and ``.md`` (atomically): Table I
    (:func:`backtests.table_one.table_markdown`) followed by the diagnostics table."""
    from backtests.json_safe import write_json
    from backtests.table_one import table_markdown
    from data_pipeline.atomic import write_text_atomic

    root = Path(root)
    j = write_json(root / f"{name}.json", table)
    md = root / f"{name}.md"
    write_text_atomic(md, table_markdown(table, synthetic) + diagnostics_markdown(table))
    return j, md


# ------------------------------------------------------------------ the walk-forward
def run_row(summary: dict) -> dict:
    """The diagnostics columns of one run's row of ``walkforward_folds.parquet``."""
    return {n: _value(summary, n, None) for n in NAMES}


def add_to_walkforward(summary: dict, rows: Sequence[dict], results: Sequence[dict]
                       ) -> dict:
    """The walk-forward summary (:func:`backtests.walkforward.summarize`) with each
    method's diagnostics: per fold ``method["folds"][i][KEY]`` and over every run of the
    method (all folds and seeds pooled) ``method[KEY]``, each {name: mean/std}; and
    ``summary[KEY + "_info"]`` (:func:`info` of ``results``, the runs' ``done.json``
    summaries). ``rows``: one per run, with ``fold``, ``lam`` and :func:`run_row`'s
    columns."""
    summary[KEY + "_info"] = info(results)
    for m in summary["methods"]:
        mine = [r for r in rows if m.get("lam") is not None and float(r["lam"]) == m["lam"]]
        for f in m["folds"]:
            fr = [r for r in mine if r["fold"] == f["fold"]]
            f[KEY] = {n: mean_std(r.get(n) for r in fr) for n in NAMES}
        m[KEY] = {n: mean_std(r.get(n) for r in mine) for n in NAMES}
    return summary


def walkforward_markdown(summary: dict) -> str:
    """The walk-forward's diagnostics as Markdown: per method one row per fold and one over
    all folds ('' without diagnostics)."""
    meta = summary.get(KEY + "_info")
    if not meta or not meta.get("runs_with_diagnostics"):
        return ""
    head = meta["columns"]
    lines = ["| fold | method | " + " | ".join(head[n] for n in NAMES) + " |",
             "|---|---|" + "---|" * len(NAMES)]
    folds = summary["folds"]
    for m in summary["methods"]:
        if KEY not in m:
            continue
        for i, f in enumerate(m["folds"]):
            name = folds[i].get("name", f"fold{f['fold']:02d}") if i < len(folds) else ""
            lines.append(f"| {name} | {m['method']} | " + " | ".join(
                _pm(f[KEY].get(n, {}), DIGITS.get(n, 3)) for n in NAMES) + " |")
        lines.append(f"| all folds | {m['method']} | " + " | ".join(
            _pm(m[KEY].get(n, {}), DIGITS.get(n, 3)) for n in NAMES) + " |")
    note = _note(meta).replace("across seeds", "across seeds (all folds: across every "
                               "fold and seed)")
    return "\n".join(["", "## Policy diagnostics", "", *lines, "", note]) + "\n"


__all__ = ["KEY", "NAMES", "UNITS", "DiagnosticsConfig", "add_to_table", "add_to_walkforward",
           "agent_diagnostics", "diagnostics_markdown", "members_diagnostics", "plain_actor",
           "shifted_panel", "walkforward_markdown", "write_experiment_table"]
