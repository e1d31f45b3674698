"""The policy diagnostics (tradelab.experiments.trading.policy_diagnostics), each against a
direct computation on a tiny network and the tiny synthetic market: a float64 replay with
a hand-written LSTM cell and central differences for the Jacobians (|z|, entropy, the
z-zeroed decisions, |d log pi / dx|), the evaluation's own positions (PnL, flip rate, the
positions under noise and under the 5-minute shift), an explicit sampling loop (the
sampled policy's PnL), a head that is blind to z (its known answers), and the population
pass against the runs alone; then the tables and the dashboards' rows."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from backtests.engine import backtest_panel
from backtests.metrics import compute_metrics
from backtests.perturb import SuiteSpec, observation_variants
from data_pipeline.synthetic import synthetic_panel
from strategies.agent import RecurrentAgent
from strategies.networks import NetConfig, RecurrentNet
from strategies.rollout import ObsAdapter
from tradelab.envs.trading import EnvConfig, TradingVectorEnv, rollout_positions
from tradelab.experiments.trading import policy_diagnostics as pd_
from tradelab.experiments.trading.data import DataSpec
from tradelab.policies import agent_positions

NET = NetConfig(obs_dim=3, lstm_hidden=4, pos_dim=3, pos_hidden=3, mlp_hidden=6)
CONFIG = pd_.DiagnosticsConfig(samples=3, sample_seed=7, chunk=100)  # chunks: 360 = 3x100+60
H = NET.lstm_hidden


def market_actor(seed: int = 0) -> RecurrentNet:
    """A random actor made to use z (its decisions follow the LSTM on ~30 % of bars)."""
    torch.manual_seed(seed)
    net = RecurrentNet(NET, 3)
    with torch.no_grad():
        net.mlp[0].weight[:, :H] *= 10
        net.pos_encoder.weight.mul_(0.1)
        net.lstm.weight_ih_l0.mul_(3)
    return net.eval()


def blind_actor() -> RecurrentNet:
    """An actor whose head has zero weights on z: sell when long, buy when flat or short
    (the position one-hot is (flat, long, short)), so its positions alternate +1, -1 from
    the first bar."""
    net = market_actor(1)
    with torch.no_grad():
        net.mlp[0].weight.zero_()
        net.mlp[0].bias.zero_()
        net.pos_encoder.weight.copy_(torch.eye(3))
        net.pos_encoder.bias.zero_()
        for k in range(3):
            net.mlp[0].weight[k, H + k] = 1.0
        head = net.head[1]
        head.weight.zero_()
        head.bias.zero_()
        head.weight[0, 1] = 5.0                       # sell <- long
        head.weight[2, 0] = head.weight[2, 2] = 5.0   # buy <- flat, short
    return net.eval()


@pytest.fixture(scope="module")
def market():
    panel = synthetic_panel("tiny")
    shifted = pd_.shifted_panel(DataSpec().to_dict())
    assert not isinstance(shifted, str)
    return panel, shifted


@pytest.fixture(scope="module")
def alone(market):
    panel, shifted = market
    agent = RecurrentAgent(market_actor(), None, ObsAdapter.trading())
    return agent, pd_.agent_diagnostics(agent, panel, EnvConfig(), shifted=shifted,
                                        config=CONFIG)


def _cell(p: dict, x, h, c):
    """One LSTM step written out (PyTorch's gate order i, f, g, o), for one cell (x (F,))
    or a batch (x (N, F))."""
    gates = x @ p["w_ih"].T + p["b_ih"] + h @ p["w_hh"].T + p["b_hh"]
    i, f, g, o = gates.chunk(4, dim=-1)
    c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
    return torch.sigmoid(o) * torch.tanh(c), c


def replay64(actor: RecurrentNet, part, positions: np.ndarray) -> dict:
    """The argmax rollout replayed in float64 from the evaluation's positions: the inputs
    the env showed (features 0 on unavailable bars, the one-hot of the position held
    before the bar, the state reset at the split's start and after every outage), the
    state before each bar, z, logits, and the direct values of the diagnostics."""
    net64 = RecurrentNet(NET, 3).double().eval()
    net64.load_state_dict({k: v.double() for k, v in actor.state_dict().items()})
    lstm = net64.lstm
    p = {"w_ih": lstm.weight_ih_l0, "w_hh": lstm.weight_hh_l0, "b_ih": lstm.bias_ih_l0,
         "b_hh": lstm.bias_hh_l0}
    avail = part.available
    x = torch.from_numpy(np.where(avail[..., None], part.features, 0.0)).double()
    held = np.zeros_like(positions)
    held[1:] = positions[:-1]
    onehot = torch.eye(3, dtype=torch.float64)[torch.from_numpy(held.astype(np.int64)) % 3]
    starts = np.zeros(avail.shape, bool)
    starts[0] = True
    starts[1:] = avail[1:] & ~avail[:-1]
    t_len, n = avail.shape
    h = torch.zeros(n, H, dtype=torch.float64)
    c = torch.zeros_like(h)
    hs, cs, zs = [], [], []
    with torch.no_grad():
        for t in range(t_len):
            keep = torch.from_numpy(~starts[t]).double()[:, None]
            h, c = h * keep, c * keep
            hs.append(h)
            cs.append(c)
            h, c = _cell(p, x[t], h, c)
            zs.append(h)
        z = torch.stack(zs)
        logits = net64.head_out(z, onehot)
        blind = net64.head_out(torch.zeros_like(z), onehot)

    def logp(x_, h_, c_, pos_):
        with torch.no_grad():
            return torch.log_softmax(net64.head_out(_cell(p, x_, h_, c_)[0], pos_), -1)

    # d log pi / dx_t by central differences in float64 (no autograd), all cells at once
    m = torch.from_numpy(avail)
    xm, hm, cm, pm = x[m], torch.stack(hs)[m], torch.stack(cs)[m], onehot[m]
    eps = 1e-6
    cols = []
    for f in range(x.shape[-1]):
        step = torch.zeros_like(xm)
        step[:, f] = eps
        cols.append((logp(xm + step, hm, cm, pm) - logp(xm - step, hm, cm, pm)) / (2 * eps))
    jac = torch.stack(cols, -1)                                            # (N, A, F)
    lp = torch.log_softmax(logits, -1)
    return {"z_abs_eval": float(z[m].abs().mean()),
            "entropy_eval": float(-(lp.exp() * lp).sum(-1)[m].mean()),
            "ignores_market": float((blind.argmax(-1) != logits.argmax(-1))[m].double().mean()),
            "input_sensitivity": float(jac.flatten(1).norm(dim=1).mean())}


def test_values_equal_a_float64_replay_and_jacobians(market, alone):
    panel, _ = market
    agent, d = alone
    part = panel.split("test")
    want = replay64(agent.actor, part, agent_positions(agent, part, EnvConfig()))
    assert d["bars"] == int(part.available.sum())
    for name, value in want.items():
        assert d[name] == pytest.approx(value, rel=2e-5, abs=1e-9), name
    assert 0.1 < d["ignores_market"] < 0.9 and d["input_sensitivity"] > 0.1
    assert 0 < d["entropy_eval"] < math.log(3)


def test_pnl_and_flip_rate_are_the_evaluations(market, alone):
    panel, _ = market
    agent, d = alone
    part = panel.split("test")
    pos = agent_positions(agent, part, EnvConfig())
    res = backtest_panel(panel, pos, "test", EnvConfig().cost_model)
    assert d["test_pnl"] == compute_metrics(res)["overall"]["total_pnl"]  # evaluate_positions'
    prev = np.zeros_like(pos)
    prev[1:] = pos[:-1]
    change = pos != prev
    bars = part.available | change | (pos != 0)      # the backtester's bars of a pair
    assert d["flip_rate"] == pytest.approx(change.sum() / bars.sum(), abs=1e-12)
    assert d["flip_rate"] > 0.05


def test_sampled_pnl_is_an_explicit_sampling_loop(market, alone):
    panel, _ = market
    agent, d = alone
    costs = EnvConfig().cost_model
    pnls = []
    for k in range(CONFIG.samples):
        rng = np.random.default_rng([CONFIG.sample_seed, k])
        env = TradingVectorEnv.evaluation(panel, "test", EnvConfig())
        state = agent.actor.initial_state(panel.n_pairs)

        def policy(obs, info, rng=rng):
            nonlocal state
            with torch.no_grad():
                logits, _, state = agent.actor.forward_step(
                    torch.from_numpy(obs["features"]), torch.from_numpy(obs["position"]),
                    state, torch.from_numpy(np.asarray(info["episode_start"], bool)))
            probs = torch.softmax(logits.double(), -1).numpy()
            return np.array([min(int(np.searchsorted(np.cumsum(row), u, side="right")), 2)
                             for row, u in zip(probs, rng.random(len(probs)), strict=True)])

        pnls.append(backtest_panel(panel, rollout_positions(env, policy), "test",
                                   costs).total)
    assert d["test_pnl_sampled"] == pytest.approx(np.mean(pnls), abs=1e-12)
    assert d["test_pnl_sampled_std"] == pytest.approx(np.std(pnls, ddof=1), abs=1e-12)
    assert len(set(np.round(pnls, 9))) == CONFIG.samples       # the samples differ


def _changed(a: np.ndarray, b: np.ndarray, both: np.ndarray) -> float:
    return float((a != b)[both].mean())


def test_noise_and_shift_changed_are_explicit_comparisons(market, alone):
    panel, shifted = market
    agent, d = alone
    env = EnvConfig()
    part = panel.split("test")
    clean = agent_positions(agent, part, env)
    variants, _ = observation_variants(panel, SuiteSpec(
        noise=(CONFIG.noise_sigma,), dropout=(), delay=(), commission=(), presets=(),
        seed=CONFIG.noise_seed))
    noisy = variants[f"noise {CONFIG.noise_sigma:g}"].split("test")
    assert d["noise_changed"] == pytest.approx(
        _changed(clean, agent_positions(agent, noisy, env), part.available), abs=1e-12)
    # the shifted bars are matched to the unshifted ones by their nominal hour
    sh = shifted.split("test")
    rows = np.searchsorted(part.timestamps, sh.timestamps - np.timedelta64(5, "m"))
    assert (part.timestamps[rows] == sh.timestamps - np.timedelta64(5, "m")).all()
    moved = agent_positions(agent, sh, env)
    both = part.available[rows] & sh.available
    assert d["shift_changed"] == pytest.approx(_changed(clean[rows], moved, both), abs=1e-12)
    assert 0 < d["noise_changed"] < d["shift_changed"] < 0.5
    assert d["absent"] == {} and d["settings"] == CONFIG.to_dict()


def test_a_head_blind_to_z_has_the_known_answers(market):
    panel, shifted = market
    agent = RecurrentAgent(blind_actor(), None, ObsAdapter.trading())
    d = pd_.agent_diagnostics(agent, panel, EnvConfig(), shifted=shifted, config=CONFIG)
    assert d["ignores_market"] == 0 and d["input_sensitivity"] == 0
    assert d["noise_changed"] == 0 and d["shift_changed"] == 0
    part = panel.split("test")
    assert part.available[:-1].all() and not part.available[-1].any()
    # +1, -1, +1, ... on every tradable bar; the split's last bar (unavailable) holds
    want = np.where(np.arange(part.n_bars) % 2 == 0, 1, -1)[:, None].repeat(panel.n_pairs, 1)
    want[-1] = want[-2]
    assert (agent_positions(agent, part, EnvConfig()) == want).all()
    assert d["flip_rate"] == pytest.approx((part.n_bars - 1) / part.n_bars, abs=1e-12)
    # on every bar one logit is 5 silu(1), the other two 0
    logp = torch.log_softmax(torch.tensor([5 * torch.nn.functional.silu(torch.tensor(1.0)),
                                           0.0, 0.0], dtype=torch.float64), -1)
    assert d["entropy_eval"] == pytest.approx(float(-(logp.exp() * logp).sum()), rel=1e-6)


def test_a_population_in_one_pass_equals_its_members_alone(market, alone):
    panel, _ = market
    agent, d = alone
    why = "no shifted panel here (test)"
    pop = pd_.members_diagnostics([market_actor(), blind_actor()], ObsAdapter.trading(),
                                  panel, EnvConfig(), shifted=why, config=CONFIG)
    assert len(pop) == 2
    assert pop[0]["shift_changed"] is None and pop[0]["absent"] == {"shift_changed": why}
    for name in pd_.NAMES:
        if name != "shift_changed":
            assert pop[0][name] == pytest.approx(d[name], rel=1e-5, abs=1e-9), name
    assert pop[1]["ignores_market"] == 0 and pop[1]["input_sensitivity"] == 0


def test_a_folder_without_the_shifted_panel_says_why(tmp_path):
    from tests._train import save_tiny_features

    save_tiny_features(tmp_path)
    why = pd_.folder_shifted_panel(tmp_path)
    assert isinstance(why, str) and "1h_shift+5" in why and "--all-shifts" in why


def _summary(lam: float, seed: int, z: float, sampled: float, returns: str = "log") -> dict:
    d = {n: 0.1 * (seed + 1) for n in pd_.NAMES}
    d.update(z_abs_eval=z, test_pnl_sampled=sampled, shift_changed=None, returns=returns,
             settings=pd_.DiagnosticsConfig().to_dict(),
             absent={"shift_changed": "no panel shifted by +5 min"})
    return {"lam": lam, "seed": seed, "test_pnl": 1.0 + seed, "test": {"flip_rate": 0.5},
            pd_.KEY: d}


def test_tables_carry_every_diagnostic_with_its_unit_and_reason():
    from backtests.table_one import table_one

    runs = [_summary(0.0, 0, 0.06, 0.1), _summary(0.0, 1, 0.08, 0.3),
            _summary(0.3, 0, 0.03, -0.2), {"lam": 0.3, "seed": 1, "test_pnl": 2.0}]
    table = pd_.add_to_table(table_one(runs), runs)
    base, contractive = table["methods"]
    assert base[pd_.KEY]["z_abs_eval"]["mean"] == pytest.approx(0.07)
    assert base[pd_.KEY]["test_pnl"]["mean"] == pytest.approx(1.5)   # the table's test PnL
    assert base[pd_.KEY]["flip_rate"]["mean"] == 0.5
    assert base[pd_.KEY]["shift_changed"]["n"] == 0
    assert contractive[pd_.KEY]["z_abs_eval"]["n"] == 1   # a run from before: not counted
    assert base["per_seed"]["1"][pd_.KEY]["test_pnl_sampled"] == 0.3
    meta = table[pd_.KEY + "_info"]
    assert meta["units"]["entropy_eval"].startswith("nats") and meta["split"] == "test"
    assert meta["absent"]["shift_changed"] == "no panel shifted by +5 min"
    md = pd_.diagnostics_markdown(table)
    assert "noise changed, sigma 0.1 (share of bars)" in md
    assert "test PnL sampled, K = 10 (PnL)" in md
    assert "0.070 ± 0.014" in md and "shift changed: absent, no panel shifted" in md
    # another reading of Eq. 6: the sampled PnL (computed on log returns) is left out
    other = pd_.add_to_table(table_one(runs), runs, "simple")
    assert other["methods"][0][pd_.KEY]["test_pnl_sampled"]["n"] == 0
    assert "log returns only" in other[pd_.KEY + "_info"]["absent"]["test_pnl_sampled"]
    json.dumps(table)


def test_walkforward_summary_has_diagnostics_per_fold_and_over_folds():
    summary = {"folds": [{"name": "fold00"}, {"name": "fold01"}],
               "methods": [{"method": "PPO-LSTM", "lam": 0.0,
                            "folds": [{"fold": 0}, {"fold": 1}]}]}
    rows = [{"fold": f, "lam": 0.0, "seed": s, **pd_.run_row(_summary(0.0, s, 0.01 * (f + 1),
                                                                        0.0))}
            for f in (0, 1) for s in (0, 1)]
    pd_.add_to_walkforward(summary, rows, [_summary(0.0, 0, 0.0, 0.0)])
    m = summary["methods"][0]
    assert m["folds"][1][pd_.KEY]["z_abs_eval"] == {"mean": 0.02, "std": 0.0, "n": 2}
    assert m[pd_.KEY]["z_abs_eval"]["mean"] == pytest.approx(0.015)
    assert m[pd_.KEY]["test_pnl"]["mean"] == pytest.approx(1.5)
    md = pd_.walkforward_markdown(summary)
    assert "| fold01 | PPO-LSTM | 0.020 ± 0.000 |" in md and "| all folds |" in md


def test_dashboard_rows_show_each_diagnostic_with_its_unit():
    from backtests.table_one import table_one
    from dashboards.policy_diagnostics import (
        policy_diagnostics_rows,
        walkforward_diagnostics_rows,
    )

    runs = [_summary(0.0, 0, 0.06, 0.1), _summary(0.0, 1, 0.08, 0.3)]
    table = pd_.add_to_table(table_one(runs), runs)
    (row,) = policy_diagnostics_rows(table)
    assert row["method"] == "PPO-LSTM" and row["seeds"] == "2"
    key = "abs(z) eval (mean over units)"
    assert row[key] == "0.070 ± 0.014" and "entropy eval (nats)" in row
    assert "shift changed, +5 min (share of bars)" in row
    summary = {"folds": [{"name": "fold00"}],
               "methods": [{"method": "PPO-LSTM", "lam": 0.0, "folds": [{"fold": 0}]}]}
    pd_.add_to_walkforward(summary, [{"fold": 0, "lam": 0.0, **pd_.run_row(r)} for r in runs],
                           runs)
    rows = walkforward_diagnostics_rows(summary)
    assert [r["fold"] for r in rows] == ["fold00", "all folds"]
    assert rows[0][key] == "0.070 ± 0.014"


@pytest.mark.slow
@pytest.mark.tool("chromium")
def test_experiment_and_walkforward_tables_and_pages_carry_the_diagnostics(tmp_path):
    """A tiny experiment (the two lambdas train as one population) and a tiny walk-forward:
    every run's done.json holds its diagnostics (test PnL the evaluation's), Table I, the
    walk-forward's tables and both pages show them with their units."""
    from dataclasses import asdict

    import pandas as pd

    from backtests.walkforward import FoldSpec
    from dashboards.browser import check_page
    from dashboards.run_page import build_dashboard
    from tests._train import tiny_config
    from tradelab.experiments.trading.diagnose_runs import experiment_diagnostics
    from tradelab.experiments.trading.grid import ExperimentSpec, retabulate, run_experiment
    from tradelab.experiments.trading.walkforward import WalkForwardSpec, run_walkforward

    root = tmp_path / "exp"
    table = run_experiment(ExperimentSpec(config=tiny_config(), lambdas=[0.0, 0.3],
                                          seeds=[0], epochs=1,
                                          data=asdict(DataSpec())), root, workers=1)
    for m in table["methods"]:
        done = json.loads((root / "runs" / f"lambda{m['lam']:g}_seed0" / "done.json")
                          .read_text())["result"]
        d = done[pd_.KEY]
        assert d["test_pnl"] == done["test_pnl"] and d["flip_rate"] == done["test"]["flip_rate"]
        assert d["shift_changed"] is not None and d["absent"] == {}
        assert m[pd_.KEY]["z_abs_eval"]["mean"] == d["z_abs_eval"]
        assert 1.0 < d["entropy_eval"] <= math.log(3)     # one epoch: near uniform
    md = (root / "table1.md").read_text()
    assert "abs(d log pi / dx) (per z-score unit)" in md and "PPO-LSTM contractive" in md
    # recomputed from the checkpoints in one pass (the runs above trained as a population)
    again = {d["run"]: d for d in experiment_diagnostics(root)}
    for m in table["methods"]:
        run = f"lambda{m['lam']:g}_seed0"
        done = json.loads((root / "runs" / run / "done.json").read_text())["result"][pd_.KEY]
        for name in pd_.NAMES:
            assert again[run][name] == pytest.approx(done[name], rel=1e-6, abs=1e-12), name
    simple = retabulate(root, "simple")
    assert simple["methods"][0][pd_.KEY]["test_pnl_sampled"]["n"] == 0
    page = build_dashboard(root)
    html = page.read_text()
    one = html[html.index('id="policy-diagnostics"'):]
    assert "ignores market (share of bars)" in one[:one.index("</table>")]
    assert "Policy diagnostics (test split)" in html
    check = check_page(page)
    assert check.ok, check

    spec = WalkForwardSpec(config=tiny_config(), folds=asdict(FoldSpec("20D", "10D", "10D",
                                                                       folds=2)),
                           lambdas=[0.0], seeds=[0], epochs=1,
                           data={"kind": "synthetic", "preset": "tiny", "seed": 0,
                                 "signal": None}, min_train_bars=100)
    wf = tmp_path / "wf"
    summary = run_walkforward(spec, wf, workers=1)
    meta = summary[pd_.KEY + "_info"]
    assert "1h_shift+5" in meta["absent"]["shift_changed"]    # the folds' folders have none
    folds = pd.read_parquet(wf / "walkforward_folds.parquet")
    for i, f in enumerate(summary["methods"][0]["folds"]):
        done = json.loads((wf / "runs" / f"fold{i:02d}_lambda0_seed0" / "done.json")
                          .read_text())["result"][pd_.KEY]
        assert f[pd_.KEY]["input_sensitivity"]["mean"] == done["input_sensitivity"]
        assert folds.loc[folds["fold"] == i, "input_sensitivity"].item() == \
            done["input_sensitivity"]
    assert "## Policy diagnostics" in (wf / "walkforward.md").read_text()
    page = build_dashboard(wf, tmp_path / "wf.html")
    assert 'id="walkforward-diagnostics"' in page.read_text()
    check = check_page(page)
    assert check.ok, check


@pytest.mark.slow
def test_a_train_runs_page_shows_its_diagnostics(cli, tiny_features, tmp_path):
    from dashboards.result_files import read_result
    from dashboards.run_page import train_sections
    from tests._train import write_small_toml
    from tradelab.experiments.trading.train_eval import DIAGNOSTICS_FILE, evaluate_train_run

    run = tmp_path / "run"
    cfg = write_small_toml(tmp_path / "small.toml")
    assert cli("train", "--config", cfg, "--features", tiny_features, "--out", run
               ).exit_code == 0
    evaluate_train_run(run)
    doc = json.loads((run / "eval" / DIAGNOSTICS_FILE).read_text())
    (m,) = doc["methods"]
    test = read_result(run / "eval" / "test").metrics["overall"]
    assert m[pd_.KEY]["test_pnl"]["mean"] == test["total_pnl"]
    assert m[pd_.KEY]["flip_rate"]["mean"] == test["flip_rate"]
    assert "1h_shift+5" in doc[pd_.KEY + "_info"]["absent"]["shift_changed"]
    sections, _, _ = train_sections(run)
    titles = [s.title for s in sections]
    assert titles[-2:] == ["Policy diagnostics (test split)", "Training curves"]


def test_the_pages_read_the_names_the_writers_write():
    from dashboards import policy_diagnostics as page
    from dashboards import result_files as reader
    from tradelab.experiments.trading import train_eval

    assert page.DIAGNOSTICS_KEY == pd_.KEY and page.DIAGNOSTICS_INFO == pd_.KEY + "_info"
    assert reader.TRAIN_DIAGNOSTICS_FILE == train_eval.DIAGNOSTICS_FILE
    assert set(pd_.info([])) >= {"names", "units", "columns", "digits", "labels", "split",
                                 "settings", "absent", "runs_with_diagnostics"}


def test_a_split_too_short_to_backtest_gives_none_with_the_reason(market):
    from dataclasses import replace

    panel, _ = market
    short = replace(panel, train_end=panel.timestamps[-1])      # one test bar
    (d,) = pd_.members_diagnostics(market_actor(), ObsAdapter.trading(), short)
    assert d["bars"] == 0 and all(d[n] is None for n in pd_.NAMES)
    assert d["absent"]["test_pnl"] == "the test split has 1 bar(s)"


def test_the_module_entry_refuses_a_folder_that_is_no_experiment(tmp_path, capsys):
    from tradelab.experiments.trading.diagnose_runs import main

    assert main([str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "experiment.json" in err[0]
    assert main([str(tmp_path), "--samples", "0"]) == 2
    assert "samples (0)" in capsys.readouterr().err
