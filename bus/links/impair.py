"""Per-link network impairment: delay, jitter, loss, burst loss, reordering, duplication.

What Linux ``tc netem`` does to an interface, done to one of the rig's four links
(:data:`LINKS`), so that a run can ask how the force loop behaves on a bad network.
The model is pure logic: :class:`Impairer` says what happens to message number ``i``
(lost, delivered once after some delay, or delivered twice), and the transport applies
it, either in plant steps under the lockstep clock (:meth:`Impairer.fate_steps`) or in
seconds on the wall clock (``bus.links.linkrx.DueLine``).

Reproducible by construction: apart from the Gilbert–Elliott chain (which has memory),
the fate of message ``i`` is a function of ``(seed, link, i)`` alone, whatever the
order or number of calls. Every random decision of a message comes from its own slot of
a counter-based generator (SplitMix64 of ``key + counter * golden``, with the key derived
from the seed and the link's name), so turning duplication on does not change the
jitter a message gets, and a rerun with the same seed replays the same network.
"""

from __future__ import annotations

import hashlib
import math
import re
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields

from forcerig.errors import ConfigError

LINKS: tuple[str, ...] = ("state", "truth", "can", "command")
"""The rig's links: plant->controller, plant->sensor, sensor->controller, controller->plant."""

JITTER_DISTS: tuple[str, ...] = ("uniform", "normal", "pareto")
"""Jitter distributions, by the name a scenario or the command line uses."""

PARETO_SHAPE = 3.0
"""Shape of the Pareto (Lomax) jitter. 3 is the smallest integer shape with a finite
variance (std = sqrt(3) * jitter) while the tail stays heavy: P(extra > x) falls as x**-3,
so one message in ~10**5 is late by more than 100 jitters."""

DEFAULT_REORDER_GAP_S = 1e-3
"""Hold-back of a reordered message when ``reorder_gap`` is unset and ``delay`` is 0, s."""


# --------------------------------------------------------------------------- parameters

_TIME_FIELDS = ("delay", "jitter", "reorder_gap")
MAX_TIME_S = 1.0  # the longest delay, jitter or hold-back of a link (1000 samples at 1 kHz)
_PROB_FIELDS = ("loss", "ge_p", "ge_r", "ge_loss_bad", "ge_loss_good", "reorder", "duplicate")


def _check_time(value: object, key: str, *, optional: bool = False) -> float | None:
    """A duration in s, in [0, MAX_TIME_S] (None allowed when ``optional``): a longer one
    is no network the rig models, and its theory would need a state per sample of it."""
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"expected a duration in s (number >= 0), got {value!r}", key=key)
    if not math.isfinite(value) or value < 0:
        raise ConfigError(f"must be a finite duration >= 0 s, got {value!r}", key=key)
    if value > MAX_TIME_S:
        raise ConfigError(f"must be at most {MAX_TIME_S:g} s, got {value!r} s", key=key)
    return float(value)


def _check_prob(value: object, key: str) -> float:
    """A probability in [0, 1]."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"expected a probability in [0, 1], got {value!r}", key=key)
    if not 0.0 <= value <= 1.0:  # also refuses NaN
        raise ConfigError(f"must be a probability in [0, 1], got {value!r}", key=key)
    return float(value)


def _check_dist(value: object, key: str) -> str:
    """One of :data:`JITTER_DISTS`."""
    if value not in JITTER_DISTS:
        raise ConfigError(
            f"unknown jitter distribution {value!r}; allowed: {', '.join(JITTER_DISTS)}", key=key
        )
    return str(value)


@dataclass(frozen=True)
class LinkImpairment:
    """What the network does to one link; the defaults do nothing.

    Each delivered copy of a message is delayed by ``delay`` plus a jitter drawn from
    ``jitter_dist`` (clipped so that no delay is negative), and possibly held back by
    ``reorder_gap`` more. A message is lost by independent loss (``loss``) or by the
    Gilbert–Elliott chain, which models bursts: it moves good->bad with probability
    ``ge_p`` and bad->good with ``ge_r`` at every message (bursts last 1/ge_r messages
    on average) and loses a message with ``ge_loss_bad`` / ``ge_loss_good`` in its state.
    """

    delay: float = 0.0
    """Mean one-way delay, s (>= 0)."""
    jitter: float = 0.0
    """Spread of the delay, s (>= 0): half-width for uniform, std for normal, mean extra
    delay for pareto."""
    jitter_dist: str = "uniform"
    """uniform: delay + U(-jitter, +jitter); normal: delay + N(0, jitter**2); pareto:
    delay + Lomax(shape 3) extra with mean jitter (a heavy tail of late messages)."""
    loss: float = 0.0
    """Probability that a message is lost, independently of all others, [0, 1]."""
    ge_p: float = 0.0
    """Gilbert–Elliott: probability of going good->bad at a message, [0, 1]; 0 = off."""
    ge_r: float = 0.0
    """Gilbert–Elliott: probability of going bad->good at a message, [0, 1]."""
    ge_loss_bad: float = 1.0
    """Gilbert–Elliott: loss probability in the bad state, [0, 1]."""
    ge_loss_good: float = 0.0
    """Gilbert–Elliott: loss probability in the good state, [0, 1]."""
    reorder: float = 0.0
    """Probability that a delivered copy is held back by ``reorder_gap`` so that it
    arrives after later messages, [0, 1]."""
    reorder_gap: float | None = None
    """Extra hold-back of a reordered copy, s; None = ``delay``, or 1 ms if delay is 0.
    It reorders only if it exceeds the link's message period."""
    duplicate: float = 0.0
    """Probability that a delivered message arrives twice, [0, 1]."""

    def __post_init__(self) -> None:
        """Validate every field (frozen, so once) and store times and probabilities as float."""
        for name in ("delay", "jitter"):
            object.__setattr__(self, name, _check_time(getattr(self, name), name))
        gap = _check_time(self.reorder_gap, "reorder_gap", optional=True)
        object.__setattr__(self, "reorder_gap", gap)
        _check_dist(self.jitter_dist, "jitter_dist")
        for name in _PROB_FIELDS:
            object.__setattr__(self, name, _check_prob(getattr(self, name), name))

    @property
    def effective_reorder_gap(self) -> float:
        """The hold-back a reordered copy gets, s (the default resolved)."""
        if self.reorder_gap is not None:
            return self.reorder_gap
        return self.delay if self.delay > 0 else DEFAULT_REORDER_GAP_S

    @property
    def burst_enabled(self) -> bool:
        """Whether the Gilbert–Elliott chain can ever leave the good state."""
        return self.ge_p > 0

    @property
    def expected_loss(self) -> float:
        """Long-run fraction of messages lost (independent and burst loss together).

        The chain's stationary bad fraction is ge_p / (ge_p + ge_r); the chain starts
        good, so a short run loses a little less.
        """
        if self.burst_enabled:
            bad = self.ge_p / (self.ge_p + self.ge_r)
            ge = bad * self.ge_loss_bad + (1 - bad) * self.ge_loss_good
        else:
            ge = self.ge_loss_good
        return 1 - (1 - self.loss) * (1 - ge)

    @property
    def is_identity(self) -> bool:
        """True if the link is untouched: every message delivered once, at once.

        Judged by effect, so unused settings (a reorder gap without reorder, a bad-state
        loss without a bad state) do not count.
        """
        no_burst = self.ge_loss_good == 0 and (self.ge_p == 0 or self.ge_loss_bad == 0)
        return (
            self.delay == 0
            and self.jitter == 0
            and self.loss == 0
            and no_burst
            and self.reorder == 0
            and self.duplicate == 0
        )


# --------------------------------------------------------------------------- parsing

_NUMBER = r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?"
_TIME_RE = re.compile(rf"^\s*({_NUMBER})\s*(s|ms|us)?\s*$")
_PROB_RE = re.compile(rf"^\s*({_NUMBER})\s*(%)?\s*$")
_TIME_UNITS = {None: 1.0, "s": 1.0, "ms": 1e-3, "us": 1e-6}
_FIELD_NAMES = tuple(f.name for f in fields(LinkImpairment))
_ARG_FIELDS = (*_FIELD_NAMES, "burst")
"""Fields a command line or table may set: the dataclass's, and ``burst`` =
``ge_p:ge_r[:ge_loss_bad[:ge_loss_good]]``."""


def _parse_time(text: str, key: str) -> float:
    """``"2ms"`` -> 0.002; a bare number is seconds; negative left for validation to refuse."""
    m = _TIME_RE.match(text)
    if not m:
        raise ConfigError(
            f"expected a duration like 2ms, 500us or 0.002 (units: s, ms, us), got {text!r}",
            key=key,
        )
    return float(m.group(1)) * _TIME_UNITS[m.group(2)]


def _parse_prob(text: str, key: str) -> float:
    """``"0.01"`` or ``"1%"`` -> 0.01."""
    m = _PROB_RE.match(text)
    if not m:
        raise ConfigError(f"expected a probability like 0.01 or 1%, got {text!r}", key=key)
    return float(m.group(1)) / (100.0 if m.group(2) else 1.0)


def parse_field(name: str, text: str, key: str) -> dict[str, object]:
    """The dataclass fields one ``FIELD=VALUE`` sets (``delay=2ms``,
    ``jitter=0.5ms:normal``, ``loss=1%``), checked against their ranges; ConfigError
    naming ``key`` otherwise. What ``--link`` parses, and the other options that take
    the same values (the kernel's netem across hosts, ``rig.hosts.parse_netem_arg``)."""
    text = text.strip()
    if name == "jitter":
        value, _, dist = text.partition(":")
        out: dict[str, object] = {"jitter": _parse_time(value, key)}
        if dist:
            out["jitter_dist"] = _check_dist(dist.strip(), key)
    elif name == "burst":
        parts = text.split(":")
        if not 2 <= len(parts) <= 4:
            raise ConfigError(
                f"expected ge_p:ge_r[:ge_loss_bad[:ge_loss_good]], got {text!r}", key=key
            )
        names = ("ge_p", "ge_r", "ge_loss_bad", "ge_loss_good")
        out = {n: _parse_prob(p, key) for n, p in zip(names, parts, strict=False)}
    elif name in _TIME_FIELDS:
        out = {name: _parse_time(text, key)}
    elif name in _PROB_FIELDS:
        out = {name: _parse_prob(text, key)}
    elif name == "jitter_dist":
        out = {name: _check_dist(text, key)}
    else:
        raise ConfigError(f"unknown field {name!r}; allowed: {', '.join(_ARG_FIELDS)}", key=key)
    for field_name, value in out.items():
        if field_name in _TIME_FIELDS:
            _check_time(value, key)
        elif field_name in _PROB_FIELDS:
            _check_prob(value, key)
    return out


def _check_link(link: object, key: str) -> str:
    """One of :data:`LINKS`."""
    if link not in LINKS:
        raise ConfigError(f"unknown link {link!r}; allowed: {', '.join(LINKS)}", key=key)
    return str(link)


def parse_link_arg(arg: str) -> tuple[str, dict[str, object]]:
    """Parse one command-line impairment, ``LINK.FIELD=VALUE``, into (link, fields).

    Examples: ``command.delay=2ms``, ``command.jitter=0.5ms:normal`` (value and
    distribution), ``state.loss=0.01`` (or ``1%``), ``can.burst=0.01:0.3`` (ge_p:ge_r,
    optionally :ge_loss_bad:ge_loss_good), ``truth.reorder_gap=3ms``. Times take s, ms
    or us (a bare number is seconds). Raises :class:`ConfigError` naming the argument
    and the allowed links, fields, distributions or range.
    """
    head, sep, value = arg.partition("=")
    head = head.strip()
    if not sep:
        raise ConfigError(f"expected LINK.FIELD=VALUE, got {arg!r}", key=head or arg)
    link, _, name = head.partition(".")
    _check_link(link, head)
    return link, parse_field(name, value, head)


def _table_value(name: str, value: object, key: str) -> dict[str, object]:
    """One scenario-table entry: numbers are SI (s, probability), strings as on the command line."""
    if isinstance(value, str):
        return parse_field(name, value, key)
    if name == "burst":
        if isinstance(value, list | tuple):
            return parse_field(name, ":".join(str(v) for v in value), key)
        raise ConfigError(f"expected [ge_p, ge_r, ...] or 'ge_p:ge_r', got {value!r}", key=key)
    if name in _TIME_FIELDS:
        return {name: _check_time(value, key, optional=name == "reorder_gap")}
    if name in _PROB_FIELDS:
        return {name: _check_prob(value, key)}
    if name == "jitter_dist":
        return {name: _check_dist(value, key)}
    raise ConfigError(f"unknown field {name!r}; allowed: {', '.join(_ARG_FIELDS)}", key=key)


def _in_file(e: ConfigError, file: str | None) -> ConfigError:
    """The same error with the scenario file's name in front (and the same key)."""
    if file is None:
        return e
    out = ConfigError(str(e), file=file)
    out.key = e.key
    return out


def impairments_from_table(
    table: Mapping[str, Mapping[str, object]], *, file: str | None = None
) -> dict[str, LinkImpairment]:
    """The impairment of every link from a scenario table; links not named are untouched.

    ``{"command": {"delay": 0.002, "jitter": 0.0005, "jitter_dist": "normal"}}``; a
    value may also be a string with units (``"2ms"``), and ``burst`` may be given as
    ``[ge_p, ge_r]`` or ``"ge_p:ge_r"``. Errors name the file and ``link.field``.
    """
    out = {link: LinkImpairment() for link in LINKS}
    try:
        for link, entries in table.items():
            _check_link(link, str(link))
            if not isinstance(entries, Mapping):
                raise ConfigError(f"expected a table of fields, got {entries!r}", key=link)
            values: dict[str, object] = {}
            for name, value in entries.items():
                values.update(_table_value(name, value, f"{link}.{name}"))
            out[link] = LinkImpairment(**values)  # every value was checked above
    except ConfigError as e:
        raise _in_file(e, file) from None
    return out


# --------------------------------------------------------------------------- randomness

_M64 = (1 << 64) - 1
_GOLDEN = 0x9E3779B97F4A7C15
_SLOTS = 16
"""Random draws reserved per message; each decision has its own slot (below)."""
_S_GE_STEP, _S_GE_LOSS, _S_LOSS, _S_DUP = 0, 1, 2, 3
_S_COPY = (4, 8)
"""First slot of each copy's draws: jitter a, jitter b, reorder."""
_U53 = 2.0**-53


def _mix64(z: int) -> int:
    """SplitMix64's output function (Steele, Lea & Flood 2014): a 64-bit bijection."""
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _M64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _M64
    return z ^ (z >> 31)


def _stream_key(seed: int, link: str) -> int:
    """The generator key of one (seed, link); the link enters by a stable hash of its name."""
    salt = int.from_bytes(hashlib.blake2b(link.encode(), digest_size=8).digest(), "little")
    return _mix64(_mix64(seed & _M64) ^ salt)


def _uniform(key: int, index: int, slot: int) -> float:
    """Draw ``slot`` of message ``index``: uniform on [0, 1), 53 bits, order-free."""
    return (_mix64((key + (index * _SLOTS + slot) * _GOLDEN) & _M64) >> 11) * _U53


def _extra_uniform(u: float, _v: float, jitter: float) -> float:
    """U(-jitter, +jitter)."""
    return jitter * (2.0 * u - 1.0)


def _extra_normal(u: float, v: float, jitter: float) -> float:
    """N(0, jitter**2) by Box–Muller (1 - u is in (0, 1], so the log is finite)."""
    return jitter * math.sqrt(-2.0 * math.log(1.0 - u)) * math.cos(2.0 * math.pi * v)


def _extra_pareto(u: float, _v: float, jitter: float) -> float:
    """Lomax (Pareto II, as numpy's ``pareto``) with shape 3 and mean ``jitter``, >= 0.

    Inverse CDF: scale * ((1 - u)**(-1/shape) - 1), mean scale / (shape - 1).
    """
    scale = jitter * (PARETO_SHAPE - 1.0)
    return scale * ((1.0 - u) ** (-1.0 / PARETO_SHAPE) - 1.0)


_JITTER: dict[str, Callable[[float, float, float], float]] = {
    "uniform": _extra_uniform,
    "normal": _extra_normal,
    "pareto": _extra_pareto,
}
"""Jitter samplers by name: (u, v, jitter) -> extra delay, s; u, v uniform on [0, 1)."""


class _GilbertElliott:
    """The burst-loss chain's states, computed in index order and cached by block.

    The chain has memory, so its state at message i needs every transition before i. It
    starts good before message 0; message i first makes its transition (draw slot
    ``_S_GE_STEP`` of i), then is judged in the new state. States are computed a block of
    ``block`` messages at a time and the ``keep`` most recently used blocks are kept; the
    state entering every block ever reached is kept too (one byte per block), so an
    evicted block is recomputed exactly from its entry state. The answer is therefore
    the same in any call order; memory is ``keep * block`` bytes plus one byte per
    ``block`` messages reached (84 kB per day of a 1 kHz link). Access in roughly
    increasing order (what a link does) is cheap; each call that lands outside the
    ``keep * block`` cached messages costs a recompute of one block (~1 ms).
    """

    def __init__(self, p: float, r: float, key: int, block: int = 1024, keep: int = 16) -> None:
        self.p, self.r, self.key = p, r, key
        self.block, self.keep = block, keep
        self._entry = bytearray(b"\x00")  # state entering block k, for k < len; 1 = bad
        self._cache: OrderedDict[int, bytearray] = OrderedDict()

    def bad(self, index: int) -> bool:
        """Whether the chain is in the bad state at message ``index``."""
        k, off = divmod(index, self.block)
        states = self._cache.get(k)
        if states is None:
            for j in range(len(self._entry) - 1, k):  # reach block k's entry state first
                self._run(j)
            states = self._run(k)
        else:
            self._cache.move_to_end(k)
        return bool(states[off])

    def _run(self, k: int) -> bytearray:
        """Compute block k from its entry state, record the next entry, cache it."""
        p, r, key, n = self.p, self.r, self.key, self.block
        s = self._entry[k]
        states = bytearray(n)
        base = k * n
        for off in range(n):
            u = _uniform(key, base + off, _S_GE_STEP)
            s = (u < p) if s == 0 else (u >= r)
            states[off] = s
        if len(self._entry) == k + 1:
            self._entry.append(s)
        self._cache[k] = states
        self._cache.move_to_end(k)
        while len(self._cache) > self.keep:
            self._cache.popitem(last=False)
        return states


class Impairer:
    """The fate of each message on one link: lost, delivered once, or twice, and when.

    ``fate(i)`` depends only on (seed, link, i) and, for burst loss, on the chain's
    history, which is itself a fixed function of (seed, link): calling it again, out of
    order or from a rerun gives the same answer. The counters count calls, so call it
    once per message sent.
    """

    def __init__(self, imp: LinkImpairment, seed: int, link: str) -> None:
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise ConfigError(f"expected an integer seed, got {seed!r}", key="seed")
        self.imp = imp
        self.seed = seed
        self.link = _check_link(link, "link")
        self._key = _stream_key(seed, link)
        self._extra = _JITTER[imp.jitter_dist]
        self._gap = imp.effective_reorder_gap
        self._ge = _GilbertElliott(imp.ge_p, imp.ge_r, self._key) if imp.burst_enabled else None
        self.messages = 0
        """Messages judged (calls of fate)."""
        self.lost = 0
        """Messages lost (no copy delivered)."""
        self.duplicated = 0
        """Messages delivered twice."""
        self.reordered = 0
        """Copies held back by the reorder gap."""

    def _lost(self, index: int) -> bool:
        """Burst loss (in the chain's state at ``index``) or independent loss."""
        imp, key = self.imp, self._key
        if self._ge is not None:
            p_loss = imp.ge_loss_bad if self._ge.bad(index) else imp.ge_loss_good
        else:
            p_loss = imp.ge_loss_good  # the chain never leaves the good state
        if p_loss > 0 and _uniform(key, index, _S_GE_LOSS) < p_loss:
            return True
        return imp.loss > 0 and _uniform(key, index, _S_LOSS) < imp.loss

    def _copy_delay(self, index: int, copy: int) -> tuple[float, bool]:
        """Delay of one delivered copy, s, and whether it was held back."""
        imp, key, slot = self.imp, self._key, _S_COPY[copy]
        d = imp.delay
        if imp.jitter > 0:
            u = _uniform(key, index, slot)
            v = _uniform(key, index, slot + 1) if imp.jitter_dist == "normal" else 0.0
            d = max(0.0, d + self._extra(u, v, imp.jitter))
        held = imp.reorder > 0 and _uniform(key, index, slot + 2) < imp.reorder
        return (d + self._gap if held else d), held

    def fate(self, index: int) -> tuple[float, ...]:
        """Delivery delays of message ``index``, s: () lost, (d,) normally, (d0, d1) duplicated.

        The first value is the original, the second the duplicate (each with its own
        jitter and reorder draw, so the duplicate may come first).
        """
        if index < 0:
            raise ValueError(f"message index must be >= 0, got {index}")
        self.messages += 1
        if self._lost(index):
            self.lost += 1
            return ()
        imp = self.imp
        copies = 1
        if imp.duplicate > 0 and _uniform(self._key, index, _S_DUP) < imp.duplicate:
            copies = 2
            self.duplicated += 1
        out = []
        for c in range(copies):
            d, held = self._copy_delay(index, c)
            self.reordered += held
            out.append(d)
        return tuple(out)

    def fate_steps(self, index: int, dt: float) -> tuple[int, ...]:
        """:meth:`fate` in whole plant steps of ``dt`` s, rounded up (0 = this step).

        A message can only be used at a step boundary, so a delay of 1.2 steps costs 2.
        Delays within 1e-9 step of a boundary count as on it (float noise of d / dt).
        """
        if not dt > 0:
            raise ValueError(f"dt must be > 0 s, got {dt}")
        return tuple(max(0, math.ceil(d / dt - 1e-9)) for d in self.fate(index))
