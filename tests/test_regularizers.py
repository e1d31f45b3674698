"""The regularizer family's plumbing: the [ppo.regularizer] table, --set, the backend it
runs on, checkpoints. Each kind's oracle test is in its own file
(the test_regularizer files beside this one)."""

from __future__ import annotations

import pytest

from data_pipeline.errors import ConfigError
from strategies.config import PPOConfig, RegularizerConfig
from tradelab.config import TrainConfig


def test_default_is_the_papers_reading_and_is_not_written():
    cfg = TrainConfig()
    assert cfg.ppo.regularizer.is_paper
    assert "regularizer" not in cfg.to_dict()["ppo"]


def test_table_round_trips_and_coef_is_lam():
    cfg = TrainConfig.from_dict({"ppo": {"regularizer": {"kind": "input_noise",
                                                         "coef": 0.05}}})
    assert cfg.ppo.lam == 0.05 and cfg.ppo.regularizer.kind == "input_noise"
    again = TrainConfig.from_dict(cfg.to_dict())
    assert again == cfg
    assert PPOConfig(**cfg.to_dict()["ppo"]) == cfg.ppo  # as a checkpoint loads it


@pytest.mark.parametrize("table, words", [
    ({"kind": "nope"}, "ppo.regularizer.kind 'nope' unknown"),
    ({"kindd": "contractive"}, "unknown key(s) ['kindd']"),
    ({"kind": "weight_decay", "target": "z"}, "applies to kind 'contractive' only"),
    ({"kind": "custom"}, "ppo.regularizer.function"),
    ({"sigma": 0}, "sigma must be > 0"),
    ({"coef": 0.1, "kind": "contractive"}, "same setting"),
])
def test_bad_tables_name_the_key(table, words):
    with pytest.raises(ConfigError, match=None) as err:
        TrainConfig.from_dict({"ppo": {"lam": 0.3, "regularizer": table}})
    assert words in str(err.value)


def test_labels_name_what_differs():
    assert RegularizerConfig().label == "contractive"
    assert RegularizerConfig(target="z", norm="squared").label == \
        "contractive(target=z,norm=squared)"


def test_set_option_merges_into_the_table():
    from tradelab.commands._common import apply_sets, parse_sets

    cfg = TrainConfig.from_dict({"ppo": {"regularizer": {"kind": "sa_ppo", "sigma": 0.2}}})
    out = apply_sets(cfg, parse_sets(["ppo.regularizer.pgd_steps=2",
                                      "ppo.regularizer.coef=0.4"], cfg))
    assert out.ppo.regularizer == RegularizerConfig(kind="sa_ppo", sigma=0.2, pgd_steps=2)
    assert out.ppo.lam == 0.4
    with pytest.raises(ConfigError, match="has no key 'bogus'"):
        parse_sets(["ppo.regularizer.bogus=1"], cfg)
    with pytest.raises(ConfigError, match="set by --lambdas"):
        parse_sets(["ppo.regularizer.coef=1"], cfg, {"ppo.lam": "--lambdas"})


def test_other_kinds_run_on_the_reference_with_the_reason():
    from strategies import backend

    why = backend.not_stock(backend.Parts(regularizer=RegularizerConfig(kind="weight_decay")))
    assert why is not None and "weight_decay" in why
    assert backend.not_stock(backend.Parts(regularizer=RegularizerConfig())) is None


def test_step_local_jacobians_equal_autograd_of_one_cell_and_eq4():
    """The step-local recomputation: z equals the replay's; its per-step Jacobian equals
    autograd's Jacobian of one LSTM cell in x_t with the past fixed; ||2 z dz/dx||_F is
    Eq. 4's closed form."""
    import torch

    from strategies.contractive import contractive_norms
    from strategies.networks import NetConfig, RecurrentNet
    from strategies.regularizers.step_local import input_jacobian_columns, step_local
    from strategies.update import Minibatch

    torch.manual_seed(0)
    t_len, b, f = 6, 3, 3
    net = RecurrentNet(NetConfig(obs_dim=f, lstm_hidden=5, mlp_hidden=4), 3)
    x = torch.randn(t_len, b, f)
    starts = torch.zeros(t_len, b, dtype=torch.bool)
    starts[3, 1] = True
    state = (torch.randn(b, 5) * 0.3, torch.randn(b, 5) * 0.3)
    pos = torch.eye(3)[torch.randint(0, 3, (t_len, b))]
    mb = Minibatch(x, pos, starts, state, state, torch.zeros(t_len, b, dtype=torch.long),
                   torch.zeros(t_len, b), torch.zeros(t_len, b), torch.zeros(t_len, b), 0.2)
    _, z = net.forward_sequence(x, pos, state, starts)
    local = step_local(net, mb, z)
    assert torch.allclose(local.z, z, atol=1e-6)
    jac = input_jacobian_columns(local.z, local.x)              # (T, B, H, F)
    cell = torch.nn.LSTMCell(f, 5)
    cell.load_state_dict({k.replace("_l0", ""): v for k, v in net.lstm.state_dict().items()})
    t, j = 4, 1
    h_prev, c_prev = z[t - 1, j].detach(), None
    # c_{t-1} by stepping the cell from the stored state (no reset in column 1 before 3)
    h, c = state[0][j], state[1][j]
    for s in range(t):
        if starts[s, j]:
            h, c = torch.zeros(5), torch.zeros(5)
        h, c = cell(x[s, j][None], (h[None], c[None]))
        h, c = h[0], c[0]
    h_prev, c_prev = h.detach(), c.detach()
    oracle = torch.autograd.functional.jacobian(
        lambda v: cell(v[None], (h_prev[None], c_prev[None]))[0][0], x[t, j])
    assert torch.allclose(jac[t, j], oracle, atol=1e-5)
    eq4 = (2 * local.z[..., None] * jac).flatten(-2).norm(dim=-1)
    assert torch.allclose(eq4, contractive_norms(net.lstm, x, z, state, starts), atol=1e-5)


def test_resume_accepts_the_regularizer_it_was_trained_with(tmp_path):
    """--resume with --set ppo.regularizer.KEY=VALUE: the saved value passes, another is
    refused naming the option."""
    import json

    from tradelab.commands._common import parse_sets
    from tradelab.commands.train import _flat
    from tradelab.training import TrainingRun

    cfg = TrainConfig.from_dict({"ppo": {"regularizer": {"kind": "weight_decay"}}})
    (tmp_path / "config.json").write_text(json.dumps(cfg.to_dict()))
    ask = {k: (f"--set {k}", v) for k, v in _flat(parse_sets(
        ["ppo.regularizer.kind=weight_decay"], TrainConfig()))}
    assert ask == {"ppo.regularizer.kind": ("--set ppo.regularizer.kind", "weight_decay")}
    assert TrainingRun.resume_config(tmp_path, ask).ppo.regularizer.kind == "weight_decay"
    other = {"ppo.regularizer.kind": ("--set ppo.regularizer.kind", "input_noise")}
    with pytest.raises(ConfigError, match="cannot change on --resume"):
        TrainingRun.resume_config(tmp_path, other)
