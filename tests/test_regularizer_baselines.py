"""The baselines (strategies/regularizers/baselines.py) and a user's own regularizer
(strategies/regularizers/custom.py), each against an independent computation: weight
decay's value and gradient against the direct formula, spectral normalisation against
torch.linalg.svdvals, input noise against noise drawn from a generator in the same state,
a custom function against the same function called directly; each also through
:func:`strategies.update.minibatch_terms`, the update's loss. Training with them is
tests/test_regularizer_training.py."""

from __future__ import annotations

import hashlib
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from data_pipeline.errors import ConfigError
from strategies.config import PPOConfig, RegularizerConfig
from strategies.contractive import contractive_norms
from strategies.networks import NetConfig, RecurrentNet
from strategies.ppo_loss import ppo_loss
from strategies.regularizers import Outputs, build
from strategies.update import Minibatch, minibatch_terms

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "custom_regularizer.py"
T, B, F, H = 6, 3, 4, 5


def _nets(dtype=torch.float64) -> tuple[RecurrentNet, RecurrentNet]:
    """A small actor and critic without dropout (two replays give the same numbers)."""
    torch.manual_seed(0)
    cfg = NetConfig(obs_dim=F, lstm_hidden=H, mlp_hidden=4, mlp_dropout=0.0,
                    head_dropout=0.0)
    return RecurrentNet(cfg, 3).to(dtype), RecurrentNet(cfg, 1).to(dtype)


def _minibatch(dtype=torch.float64) -> Minibatch:
    g = torch.Generator().manual_seed(1)
    starts = torch.zeros(T, B, dtype=torch.bool)
    starts[3, 1] = True
    state = (0.3 * torch.randn(B, H, generator=g, dtype=dtype),
             0.3 * torch.randn(B, H, generator=g, dtype=dtype))
    pos = torch.eye(3, dtype=dtype)[torch.randint(0, 3, (T, B), generator=g)]
    return Minibatch(x=torch.randn(T, B, F, generator=g, dtype=dtype), pos=pos,
                     starts=starts, actor_state=state, critic_state=state,
                     actions=torch.randint(0, 3, (T, B), generator=g),
                     logp=torch.full((T, B), -1.1, dtype=dtype),
                     advantages=torch.randn(T, B, generator=g, dtype=dtype),
                     returns=torch.randn(T, B, generator=g, dtype=dtype), clip_eps=0.2)


def _config(kind: str, lam: float, **table) -> PPOConfig:
    return PPOConfig(lam=lam, seed=3, regularizer=RegularizerConfig(kind=kind, **table))


def _terms(actor, critic, mb, cfg):
    reg = build(cfg)
    return minibatch_terms(actor, critic, mb, cfg, ppo_loss, contractive_norms, reg)


def _grads(loss, params):
    return torch.autograd.grad(loss, params, allow_unused=True)


def _f(t: torch.Tensor) -> float:
    return float(t.detach())


def _outputs(actor, critic, mb) -> Outputs:
    logits, z = actor.forward_sequence(mb.x, mb.pos, mb.actor_state, mb.starts)
    values, _ = critic.forward_sequence(mb.x, mb.pos, mb.critic_state, mb.starts)
    return Outputs(logits, z, values[..., 0])


# --- weight decay --------------------------------------------------------------------------

def test_weight_decay_is_the_sum_of_squared_actor_weights_with_gradient_2w():
    actor, critic = _nets()
    mb = _minibatch()
    weights = [actor.lstm.weight_ih_l0, actor.lstm.weight_hh_l0, actor.pos_encoder.weight,
               actor.mlp[0].weight, actor.head[1].weight]
    direct = sum(float((w.detach() ** 2).sum()) for w in weights)
    reg = build(_config("weight_decay", 0.01))
    penalty = reg.penalty(actor, mb, _outputs(actor, critic, mb))
    assert _f(penalty) == pytest.approx(direct, rel=1e-12)
    params = list(actor.parameters())
    grads = _grads(penalty, params)
    decayed = {id(w) for w in weights}
    for p, g in zip(params, grads, strict=True):
        if id(p) in decayed:
            torch.testing.assert_close(g, 2 * p.detach(), rtol=1e-12, atol=0)
        else:  # a bias
            assert g is None or not g.any()
    # in J: lam * the formula, its gradient 2 lam w on the actor's weights, none on the
    # critic (the PPO loss's gradient is the same on both sides)
    cfg = _config("weight_decay", 0.01)
    with_wd = _terms(actor, critic, mb, cfg)
    without = _terms(actor, critic, mb, replace(cfg, lam=0.0))
    assert _f(with_wd.loss - without.loss) == pytest.approx(0.01 * direct, rel=1e-9)
    assert _f(with_wd.contractive) == pytest.approx(direct, rel=1e-12)
    all_params = [*actor.parameters(), *critic.parameters()]
    for p, a, b in zip(all_params, _grads(with_wd.loss, all_params),
                       _grads(without.loss, all_params), strict=True):
        a = torch.zeros_like(p) if a is None else a
        b = torch.zeros_like(p) if b is None else b
        want = 2 * 0.01 * p.detach() if id(p) in decayed else torch.zeros_like(p)
        torch.testing.assert_close(a - b, want, rtol=1e-9, atol=1e-15)


# --- spectral normalisation -----------------------------------------------------------------

def _with_singular_values(actor: RecurrentNet, values: list[float]) -> torch.Tensor:
    """Set the actor's weight_ih_l0 (4H, F) to U diag(values) V^T; returns a copy."""
    g = torch.Generator().manual_seed(2)
    w = actor.lstm.weight_ih_l0
    u, _ = torch.linalg.qr(torch.randn(w.shape[0], F, generator=g, dtype=w.dtype))
    v, _ = torch.linalg.qr(torch.randn(F, F, generator=g, dtype=w.dtype))
    with torch.no_grad():
        w.copy_(u @ torch.diag(torch.tensor(values, dtype=w.dtype)) @ v.T)
    return w.detach().clone()


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_spectral_norm_rescales_the_input_weights_to_the_bound(dtype):
    actor, _ = _nets(dtype)
    before = _with_singular_values(actor, [3.0, 2.0, 1.0, 0.5])
    others = {k: v.clone() for k, v in actor.state_dict().items() if k != "lstm.weight_ih_l0"}
    reg = build(_config("spectral_norm", 0.5))               # bound 1 / 0.5 = 2
    reg.after_step(actor)
    after = actor.lstm.weight_ih_l0.detach().clone()
    tol = 1e-12 if dtype == torch.float64 else 1e-6
    s = torch.linalg.svdvals(after)
    assert float(s[0]) <= 2.0 * (1 + tol) and float(s[0]) == pytest.approx(2.0, rel=tol)
    # one scale for the whole matrix: every singular value times 2/3, the directions kept
    torch.testing.assert_close(s, torch.tensor([2.0, 4 / 3, 2 / 3, 1 / 3], dtype=dtype),
                               rtol=tol * 10, atol=0)
    torch.testing.assert_close(after, before * (2.0 / 3.0), rtol=tol * 10, atol=tol)
    for k, v in actor.state_dict().items():
        if k != "lstm.weight_ih_l0":
            assert torch.equal(v, others[k]), k          # nothing else is touched
    # projected twice: still at the bound, barely moved (only float rounding is over it)
    reg.after_step(actor)
    torch.testing.assert_close(actor.lstm.weight_ih_l0.detach(), after, rtol=tol, atol=0)
    # within the bound: left as it is, bit for bit
    actor2, _ = _nets(dtype)
    w2 = _with_singular_values(actor2, [3.0, 2.0, 1.0, 0.5])
    build(_config("spectral_norm", 0.25)).after_step(actor2)  # bound 4 > 3
    assert torch.equal(actor2.lstm.weight_ih_l0.detach(), w2)


def test_spectral_norm_of_a_fresh_lstm_and_without_a_bound():
    actor, _ = _nets(torch.float32)
    w = actor.lstm.weight_ih_l0.detach().clone()
    sigma = float(torch.linalg.svdvals(w)[0])
    build(_config("spectral_norm", 2.0 / sigma)).after_step(actor)   # half of sigma
    got = torch.linalg.svdvals(actor.lstm.weight_ih_l0.detach())
    assert float(got[0]) == pytest.approx(sigma / 2, rel=1e-6)
    torch.testing.assert_close(got, torch.linalg.svdvals(w) / 2, rtol=1e-5, atol=1e-7)
    assert build(_config("spectral_norm", 0.0)).bound == float("inf")


def test_kinds_without_a_penalty_refuse_an_optimizer_of_their_own():
    for kind in ("input_noise", "spectral_norm"):
        with pytest.raises(ConfigError, match=f"kind '{kind}' has no penalty term"):
            build(_config(kind, 0.1, optimizer="sgd"))


# --- input noise ----------------------------------------------------------------------------

def test_input_noise_is_lam_times_the_generators_normal_draws():
    mb = _minibatch(torch.float32)
    x = mb.x.clone()
    reg = build(_config("input_noise", 0.3))
    oracle = torch.Generator()
    oracle.set_state(reg.generator.get_state())
    first, second = reg.augment(mb), reg.augment(mb)
    want1 = x + 0.3 * torch.randn(x.shape, generator=oracle)
    want2 = x + 0.3 * torch.randn(x.shape, generator=oracle)
    assert torch.equal(first.x, want1) and torch.equal(second.x, want2)
    assert not torch.equal(first.x, second.x)             # a fresh draw per minibatch
    assert torch.equal(mb.x, x)                           # the rollout's inputs stay clean
    for name in ("pos", "starts", "actions", "logp", "advantages", "returns"):
        assert getattr(first, name) is getattr(mb, name), name
    # noise of std 0.3 (feature units): the sample's spread over 72 draws
    assert 0.15 < float((first.x - x).std()) < 0.45
    # the same seed draws the same noise, another seed other noise
    again = build(_config("input_noise", 0.3)).augment(mb)
    other = build(replace(_config("input_noise", 0.3), seed=4)).augment(mb)
    assert torch.equal(again.x, first.x) and not torch.equal(other.x, first.x)


def test_input_noise_trains_on_the_noisy_minibatch_in_the_update():
    actor, critic = _nets(torch.float32)
    mb = _minibatch(torch.float32)
    cfg = _config("input_noise", 0.2)
    reg = build(cfg)
    oracle = torch.Generator()
    oracle.set_state(reg.generator.get_state())
    got = minibatch_terms(actor, critic, mb, cfg, ppo_loss, contractive_norms, reg)
    noisy = replace(mb, x=mb.x + 0.2 * torch.randn(mb.x.shape, generator=oracle))
    want = _terms(actor, critic, noisy, replace(cfg, lam=0.0))   # plain PPO on noisy x
    assert torch.equal(got.loss, want.loss) and torch.isnan(got.contractive)
    params = [*actor.parameters(), *critic.parameters()]
    for a, b in zip(_grads(got.loss, params), _grads(want.loss, params), strict=True):
        assert (a is None and b is None) or torch.equal(a, b)
    clean = _terms(actor, critic, mb, replace(cfg, lam=0.0))
    assert not torch.equal(got.loss, clean.loss)          # the noise reached the loss


# --- a user's own regularizer ---------------------------------------------------------------

PENALTY_SOURCE = """
import torch

def smooth(actor, mb, out):
    step = (out.logits[1:] - out.logits[:-1]).square().mean()
    return step + 0.1 * actor.lstm.weight_ih_l0.abs().sum() + 0.0 * out.values.sum()

SCALE = 3
def wrong_args(actor):
    return torch.zeros(())
def returns_float(actor, mb, out):
    return 0.5
def returns_vector(actor, mb, out):
    return out.z.mean(dim=(0, 1))
def returns_long(actor, mb, out):
    return torch.tensor(3)
def returns_nan(actor, mb, out):
    return out.z.sum() * float("nan")
"""


@pytest.fixture
def penalty_file(tmp_path) -> Path:
    path = tmp_path / "penalties.py"
    path.write_text(PENALTY_SOURCE)
    return path


def _custom(function: str):
    return build(_config("custom", 0.1, function=function))


def test_a_custom_function_is_its_direct_call_value_and_gradient(penalty_file):
    actor, critic = _nets()
    mb = _minibatch()
    reg = _custom(f"{penalty_file}:smooth")
    namespace: dict = {}
    exec(compile(PENALTY_SOURCE, "direct", "exec"), namespace)  # the same code, apart
    # two replays (one graph each), equal without dropout
    got = reg.penalty(actor, mb, _outputs(actor, critic, mb))
    want = namespace["smooth"](actor, mb, _outputs(actor, critic, mb))
    assert _f(got) == pytest.approx(_f(want), rel=1e-12)
    params = list(actor.parameters())
    for a, b in zip(_grads(got, params), _grads(want, params), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=0)
    # in J: lam times it, on the actor only
    cfg = _config("custom", 0.1, function=f"{penalty_file}:smooth")
    delta = _terms(actor, critic, mb, cfg).loss - _terms(actor, critic, mb,
                                                         replace(cfg, lam=0.0)).loss
    assert _f(delta) == pytest.approx(0.1 * _f(want), rel=1e-9)
    record = reg.record()
    assert record == {"kind": "custom", "label": f"custom(function={penalty_file}:smooth)",
                      "module": str(penalty_file), "function": "smooth",
                      "source": str(penalty_file.resolve()),
                      "source_sha256": hashlib.sha256(penalty_file.read_bytes()).hexdigest()}


def test_a_custom_function_from_a_dotted_module(tmp_path, monkeypatch):
    pkg = tmp_path / "userpkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "terms.py").write_text(PENALTY_SOURCE)
    monkeypatch.syspath_prepend(str(tmp_path))
    reg = _custom("userpkg.terms:smooth")
    actor, critic = _nets()
    mb = _minibatch()
    assert _f(reg.penalty(actor, mb, _outputs(actor, critic, mb))) > 0
    rec = reg.record()
    assert rec["module"] == "userpkg.terms" and rec["source"] == str(
        (pkg / "terms.py").resolve())
    assert rec["source_sha256"] == hashlib.sha256(PENALTY_SOURCE.encode()).hexdigest()


def test_an_edited_file_is_loaded_afresh(penalty_file):
    first = _custom(f"{penalty_file}:smooth")
    penalty_file.write_text(PENALTY_SOURCE.replace("0.1 *", "0.2 *"))
    second = _custom(f"{penalty_file}:smooth")
    assert first.record()["source_sha256"] != second.record()["source_sha256"]
    actor, critic = _nets()
    mb = _minibatch()
    out = _outputs(actor, critic, mb)
    assert _f(second.penalty(actor, mb, out)) > _f(first.penalty(actor, mb, out))


@pytest.mark.parametrize("function, words", [
    ("{dir}/missing.py:smooth", "no Python file"),
    ("no_such_module_xyz:smooth", "no module 'no_such_module_xyz'"),
    ("{file}:absent", "has no 'absent' (its callables: "),
    ("{file}:SCALE", "SCALE is not callable (a int)"),
    ("{file}:wrong_args", "cannot be called as wrong_args(actor, minibatch, outputs)"),
    ("{file}", "use 'module:function'"),
    ("{raising}:f", "raised ZeroDivisionError: division by zero"),
])
def test_a_bad_function_setting_is_one_line(penalty_file, function, words):
    raising = penalty_file.parent / "raising.py"
    raising.write_text("1 / 0\n")
    spec = function.format(dir=penalty_file.parent, file=penalty_file, raising=raising)
    with pytest.raises(ConfigError) as err:
        _custom(spec)
    line = str(err.value)
    assert "\n" not in line and line.startswith(f"ppo.regularizer.function {spec!r}")
    assert words in line


@pytest.mark.parametrize("name, words", [
    ("returns_float", "returned 0.5 (a float, not a tensor)"),
    ("returns_vector", f"returned a tensor of shape ({H},)"),
    ("returns_long", "returned a torch.int64 tensor"),
    ("returns_nan", "returned nan"),
])
def test_a_bad_value_names_the_function_and_what_it_returned(penalty_file, name, words):
    actor, critic = _nets()
    mb = _minibatch()
    reg = _custom(f"{penalty_file}:{name}")
    with pytest.raises(ConfigError) as err:
        reg.penalty(actor, mb, _outputs(actor, critic, mb))
    line = str(err.value)
    assert "\n" not in line and f"'{penalty_file}:{name}' {words}" in line
    assert "finite 0-d floating-point tensor" in line


def test_the_example_is_the_expected_position_change():
    """examples/custom_regularizer.py against the expectation written out per cell."""
    actor, critic = _nets()
    mb = _minibatch()
    reg = _custom(f"{EXAMPLE}:expected_turnover")
    out = _outputs(actor, critic, mb)
    got = reg.penalty(actor, mb, out)
    probs = torch.softmax(out.logits.detach(), dim=-1)
    held_of = {0: 0.0, 1: 1.0, 2: -1.0}                # one-hot order: flat, long, short
    total = 0.0
    for t in range(T):
        for b in range(B):
            held = held_of[int(mb.pos[t, b].argmax())]
            total += sum(float(probs[t, b, a]) * abs(target - held)
                         for a, target in enumerate((-1.0, 0.0, 1.0)))
    assert _f(got) == pytest.approx(total / (T * B), rel=1e-12)
    assert all(g is not None and g.abs().sum() > 0
               for g in _grads(got, [actor.head[1].weight, actor.lstm.weight_ih_l0]))
