"""The members of a bake-off (:mod:`tradelab.experiments.trading.bakeoff`): a regularizer
config written as one string, and the strengths (``ppo.lam``) the selection tries for it.

A member is written ``KIND[:KEY=VALUE[,KEY=VALUE...]][@L1,L2,...]``:

- ``KIND``: a regularizer kind (:data:`strategies.regularizers.KINDS`);
- ``KEY=VALUE``: keys of the ``[ppo.regularizer]`` table
  (:class:`strategies.config.RegularizerConfig`: target, norm, reduction, jacobian, sigma,
  pgd_steps, function, optimizer, lr), each VALUE a TOML literal (a bare word is a
  string), e.g. ``contractive:target=z,norm=squared`` or ``sa_ppo:pgd_steps=2``;
  ``custom:function=mymod:penalty`` (the colon after the first belongs to the value);
- ``@L1,L2,...``: the strengths to select among (default: :func:`default_strengths`).

``baseline`` is the PPO without a penalty (``ppo.lam = 0``); every bake-off has it, and it
chooses its epochs the way the members do.

The default strengths are starting points spanning two decades around where each
penalty's value puts it next to the paper's at the start of training (the values measured
in docs/regularizers.md); the selection records every candidate's score and measured
gradient ratio, so a member whose best strength sits at an edge says to widen them
(``--strengths``).
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass, field

from tradelab.errors import ConfigError

BASELINE = "baseline"

# Thirteen members: the paper's Eq. 4, four other readings of it, the penalties that
# shrinking z cannot meet, and the reviewer's baselines (docs/regularizers.md). The whole
# history's Jacobian (contractive:jacobian=history) is left out: 24-35x the paper's reading
# per minibatch (docs/regularizers.md, the readings' cost), an hour per 150-epoch run.
DEFAULT_MEMBERS: tuple[str, ...] = (
    "contractive",
    "contractive:target=z",
    "contractive:target=logpi",
    "contractive:norm=squared",
    "contractive:reduction=batch",
    "normalized_jacobian",
    "policy_sensitivity",
    "caps_temporal",
    "caps_spatial",
    "sa_ppo",
    "input_noise",
    "weight_decay",
    "spectral_norm",
)

# Strengths per kind (ppo.lam): a penalty's weight, input_noise's noise std (feature
# units, the panels are z-scored) and spectral_norm's 1 / bound on the largest singular
# value of the LSTM input weights. The penalties' strengths span two decades of the measured
# gradient ratio (penalty over PPO loss on the actor, linear in lam) around the paper's
# 1.13 at lam 0.3, as the 20-epoch development bake-off measured them
# (docs/regularizers.md, "Members and their strengths").
DEFAULT_STRENGTHS: dict[str, tuple[float, ...]] = {
    "contractive": (0.003, 0.03, 0.3),
    "normalized_jacobian": (0.0003, 0.003, 0.03),
    "policy_sensitivity": (1.0, 10.0, 100.0),
    "caps_temporal": (1.0, 10.0, 100.0),
    "caps_spatial": (1e3, 1e4, 1e5),
    "sa_ppo": (2e3, 2e4, 2e5),
    "input_noise": (0.05, 0.1, 0.3),
    "weight_decay": (1e-5, 1e-4, 1e-3),
    "spectral_norm": (1.0, 2.0, 4.0),
    "custom": (0.01, 0.1, 1.0),
}
# The readings of Eq. 4 whose scale differs from the paper's on a trading minibatch
# (docs/regularizers.md, "What the readings measure"; keyed by the option that changes it,
# the first that applies wins): the squared norm ~1/27 of it, one norm over the minibatch
# 92-114x, the sum 8192x (T x B), the Jacobian of z 4-7x, that of log pi 0.14x at the
# start and ~1x after training; the history's and the last step's are within 1.3x.
READING_STRENGTHS: tuple[tuple[str, str, tuple[float, ...]], ...] = (
    ("norm", "squared", (0.1, 1.0, 10.0)),
    ("reduction", "sum", (3e-7, 3e-6, 3e-5)),
    ("reduction", "batch", (3e-4, 3e-3, 3e-2)),
    ("target", "z", (0.001, 0.01, 0.1)),
    ("target", "logpi", (0.01, 0.1, 1.0)),
)

_MEMBER_FORM = ("KIND[:KEY=VALUE,...][@L1,L2,...], e.g. contractive:target=z@0.001,0.01,0.1 "
                "or sa_ppo:pgd_steps=2")
_SAFE = re.compile(r"[^A-Za-z0-9.+-]+")


@dataclass(frozen=True)
class Member:
    """One member of a bake-off.

    Attributes:
        name: the member as written (``contractive:target=z``; ``baseline``).
        regularizer: its ``[ppo.regularizer]`` table (empty: the default, for the
            baseline).
        strengths: the values of ``ppo.lam`` the selection tries ((0.0,) for the
            baseline).
    """

    name: str
    regularizer: dict = field(default_factory=dict)
    strengths: tuple[float, ...] = (0.0,)

    @property
    def is_baseline(self) -> bool:
        return self.name == BASELINE

    @property
    def kind(self) -> str:
        return BASELINE if self.is_baseline else str(self.regularizer["kind"])

    @property
    def label(self) -> str:
        """The regularizer's short name (:attr:`strategies.config.RegularizerConfig.label`),
        ``baseline`` for the baseline."""
        if self.is_baseline:
            return BASELINE
        from strategies.config import RegularizerConfig

        return RegularizerConfig(**self.regularizer).label

    @property
    def slug(self) -> str:
        """The member's name in run folder names: ``=`` as ``-``, other characters than
        letters, digits and ``.+-`` as ``_`` (``contractive:target=z`` ->
        ``contractive_target-z``)."""
        return _SAFE.sub("_", self.name.split("@")[0].replace("=", "-")).strip("_")

    def to_dict(self) -> dict:
        return {"name": self.name, "regularizer": dict(self.regularizer),
                "strengths": list(self.strengths)}

    @classmethod
    def from_dict(cls, d: dict) -> Member:
        return cls(d["name"], dict(d.get("regularizer", {})),
                   tuple(float(x) for x in d["strengths"]))


def baseline() -> Member:
    return Member(BASELINE)


def _literal(text: str):
    """A TOML literal (``2``, ``0.5``, ``true``, ``"z"``); anything else is the text."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_strengths(text: str, what: str) -> tuple[float, ...]:
    """``'0.01,0.1,1'`` -> (0.01, 0.1, 1.0): distinct finite numbers > 0 (0 is the baseline,
    which every bake-off has), in the order given; :class:`ConfigError` naming ``what``."""
    items = [t.strip() for t in str(text).split(",")]
    if not items or any(not t for t in items):
        raise ConfigError(f"{what}: strengths {text!r} have an empty item: use numbers > 0 "
                          "like 0.01,0.1,1")
    try:
        values = tuple(float(t) for t in items)
    except ValueError:
        raise ConfigError(f"{what}: strengths {text!r} are not numbers: use numbers > 0 like "
                          "0.01,0.1,1") from None
    bad = [v for v in values if not (math.isfinite(v) and v > 0)]
    if bad:
        raise ConfigError(f"{what}: strength {bad[0]:g} must be a finite number > 0 (lambda 0 "
                          "is the baseline, which the bake-off always trains)")
    if len(set(values)) != len(values):
        raise ConfigError(f"{what}: strengths {text!r} repeat a value: give each once")
    return values


def default_strengths(regularizer: dict) -> tuple[float, ...]:
    """The strengths of a member without ``@...``: its reading's (:data:`READING_STRENGTHS`,
    for kind 'contractive') or its kind's (:data:`DEFAULT_STRENGTHS`)."""
    kind = regularizer["kind"]
    if kind == "contractive":
        for key, value, strengths in READING_STRENGTHS:
            if regularizer.get(key) == value:
                return strengths
    return DEFAULT_STRENGTHS[kind]


def member_table(text: str, option: str = "--member") -> tuple[dict, str | None]:
    """The ``[ppo.regularizer]`` table written in ``text`` (module docstring) and its
    ``@...`` strengths text (None without ``@``), the table checked by
    :class:`strategies.config.RegularizerConfig` (not built: :func:`parse_member` does)."""
    raw = str(text).strip()
    body, at, strengths_text = raw.partition("@")
    kind, colon, rest = body.partition(":")
    kind = kind.strip()
    from strategies.regularizers import KINDS

    if not kind or kind not in KINDS:
        raise ConfigError(f"{option} {raw!r}: unknown kind {kind!r}; use one of "
                          f"{', '.join(KINDS)} or baseline ({_MEMBER_FORM})")
    table: dict = {"kind": kind}
    if colon:
        # split KEY=VALUE items at commas that start a new KEY= (a value may hold a colon)
        for item in re.split(r",(?=\s*[A-Za-z_]\w*\s*=)", rest):
            key, eq, value = item.partition("=")
            key = key.strip()
            if not eq or not key.isidentifier() or not value.strip():
                raise ConfigError(f"{option} {raw!r}: {item!r} is not KEY=VALUE "
                                  f"({_MEMBER_FORM})")
            if key in ("kind", "coef", "lam"):
                raise ConfigError(f"{option} {raw!r}: {key} is not an option of a member "
                                  "(the kind comes before the colon, the strengths after @)")
            if key in table:
                raise ConfigError(f"{option} {raw!r}: {key} is given twice")
            table[key] = _literal(value.strip())
    from strategies.config import RegularizerConfig

    try:
        RegularizerConfig.from_table(table, "ppo.regularizer")
    except (ConfigError, TypeError, ValueError) as exc:
        raise ConfigError(f"{option} {raw!r}: {exc}") from None
    return table, (strengths_text if at else None)


def parse_member(text: str, by_kind: dict[str, tuple[float, ...]] | None = None,
                 option: str = "--member") -> Member:
    """The :class:`Member` written ``text`` (module docstring): its table
    (:func:`member_table`), its strengths from ``@...``, else ``by_kind[kind]``
    (``--strengths KIND=...``), else the defaults; the regularizer is built once
    (:func:`check_available`), so a member this tradelab cannot train is refused here, in
    one line naming it."""
    raw = str(text).strip()
    if raw == BASELINE:
        return baseline()
    table, strengths_text = member_table(raw, option)
    kind = table["kind"]
    if strengths_text is not None:
        strengths = parse_strengths(strengths_text, f"{option} {raw!r}")
    elif by_kind and kind in by_kind:
        strengths = by_kind[kind]
    else:
        strengths = default_strengths(table)
    member = Member(raw, table, strengths)
    check_available(member, option)
    return member


def check_available(member: Member, option: str = "--member") -> None:
    """Build the member's regularizer once (:func:`strategies.regularizers.build`) at its
    first strength: a kind whose module this tradelab lacks, a reading not built yet or a
    custom function that does not import is one :class:`ConfigError` line now, not a
    failure an hour into the bake-off."""
    from strategies.config import PPOConfig, RegularizerConfig
    from strategies.regularizers import build

    cfg = PPOConfig(lam=member.strengths[0],
                    regularizer=RegularizerConfig.from_table(dict(member.regularizer)))
    try:
        build(cfg)
    except ImportError as exc:
        raise ConfigError(f"{option} {member.name!r}: kind {member.kind!r} is not available "
                          f"in this tradelab ({exc})") from None
    except (ConfigError, ValueError, AttributeError, TypeError) as exc:
        raise ConfigError(f"{option} {member.name!r}: {exc}") from None


def parse_strength_tables(items: list[str] | None, option: str = "--strengths"
                          ) -> dict[str, tuple[float, ...]]:
    """``['contractive=0.01,0.1,1', 'sa_ppo=0.1,1']`` -> ``{kind: strengths}``: the
    strengths of every member of KIND written without ``@...``."""
    from strategies.regularizers import KINDS

    out: dict[str, tuple[float, ...]] = {}
    for item in items or ():
        kind, eq, text = str(item).partition("=")
        kind = kind.strip()
        if not eq or kind not in KINDS:
            raise ConfigError(f"{option} {item!r}: use KIND=L1,L2,... with KIND one of "
                              f"{', '.join(KINDS)}, e.g. {option} contractive=0.01,0.1,1")
        if kind in out:
            raise ConfigError(f"{option} {kind} is given twice: give one list")
        out[kind] = parse_strengths(text, f"{option} {item!r}")
    return out


def parse_members(texts: list[str] | None, strengths: list[str] | None = None,
                  option: str = "--member") -> list[Member]:
    """The members of ``--member`` (repeatable; default :data:`DEFAULT_MEMBERS`) with the
    ``--strengths`` tables, the baseline first (added where not written); two members of
    one regularizer (the same label) are refused."""
    by_kind = parse_strength_tables(strengths)
    members = [baseline()]
    seen = {BASELINE: BASELINE}
    for text in (texts or DEFAULT_MEMBERS):
        m = parse_member(text, by_kind, option)
        if m.is_baseline:
            continue
        if m.label in seen:
            raise ConfigError(f"{option} {text!r} is the regularizer {m.label} again "
                              f"({seen[m.label]!r}): give each member once")
        slugs = {baseline().slug, *(x.slug for x in members)}
        if m.slug in slugs:
            raise ConfigError(f"{option} {text!r}: its folder name {m.slug!r} is another "
                              "member's; write its options differently")
        seen[m.label] = text
        members.append(m)
    return members


__all__ = ["BASELINE", "DEFAULT_MEMBERS", "DEFAULT_STRENGTHS", "READING_STRENGTHS", "Member",
           "baseline", "check_available", "default_strengths", "member_table", "parse_member",
           "parse_members", "parse_strength_tables", "parse_strengths"]
