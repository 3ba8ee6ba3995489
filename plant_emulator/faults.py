"""Fault injection: what the emulator does wrong on purpose, so a controller can be tested.

An injection is written ``KIND:key=value,key=value`` (``edcal emulate --inject``), parsed once
at start-up by :meth:`FaultPlan.parse` into data; the emulator asks the plan at three points
only, so a run without injections pays nothing:

* every received frame, when a plan drops received frames (:meth:`FaultPlan.drop_received`);
* every SYNC (:meth:`FaultPlan.at_sync`): encoder freezes, drive faults, power loss, and what
  happens to the frames of that SYNC (corruption, delay);
* every frame sent (:meth:`FaultPlan.outgoing`): drops and the corruption decided at the SYNC.

Between SYNCs in real time, time-triggered drive faults and power losses are also checked
(:meth:`FaultPlan.due_between_syncs`).

Time ``t`` is the emulator's: plant time in lock-step (it moves only on SYNC, so a run is
reproducible), wall time since the emulator started in real time. ``sync=N`` counts SYNCs
(1 = the first), in both modes. Random choices (drops, garbage bytes) come from one
``random.Random`` per kind and CAN identifier, seeded from ``seed``: the same traffic meets
the same drops whatever else is on the bus (heartbeats do not shift the sequence).
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field
from typing import Iterable

from drivers.cia402.emcy import EmcyCode, emcy_meaning
from user_errors import UserError

#: Exit status of an injected power loss (``die``), unless ``status=`` says otherwise.
POWER_LOSS_EXIT_STATUS = 3
DEFAULT_FAULT_CODE = int(EmcyCode.GENERIC)
#: Times compare with this slack: plant time is a sum of periods, and "at=0.003" means the
#: SYNC at 3 ms even when 30 x 100 us adds up to 2.9999999999999996 ms.
TIME_SLACK_S = 1e-9

GRAMMAR = """\
fault injection (--inject KIND:key=value,..., repeatable; times: plant time [s] in lock-step,
wall time since start [s] in real time; sync=N is the N-th SYNC in both):
  drop:p=FRACTION[,dir=rx|tx|both][,ids=IDS][,WINDOW]
      drop that fraction of frames received (rx), sent (tx) or both (default both); IDS is
      0x281, 0x281-0x284, or a name (sync, nmt, rpdo1, tpdo1, tpdo2, emcy, heartbeat, sdo),
      several joined by '+'; seeded by --seed, per identifier
  delay:us=D[,every=N][,WINDOW]
      hold the frames a SYNC produces (EMCY, TPDO1, TPDO2) for D us of wall time before sending
  WINDOW: from=T,until=T [s] and/or from_sync=N,until_sync=N (from the N-th SYNC on; for
      received frames, those after it)
  corrupt:(at=T|sync=N|every=N)[,mode=length|garbage][,node=N]
      the synchronous TPDOs of that SYNC (of drive N, default all): length = one byte short
      (one byte long for frames under 8 bytes), garbage = random bytes of the right length
  freeze:joint=J,(at=T|sync=N)[,until=T]
      joint J's encoder stops: its drive reports the position of that SYNC and velocity 0
  fault:node=N,(at=T|sync=N)[,code=0x1000]
      drive N faults: EMCY with that code, statusword FAULT, torque off
  die:(at=T|sync=N)[,status=3]
      the emulator process exits at once (os._exit) without a goodbye frame, as if the
      power went; exit status 3 unless status= says otherwise"""

_KEYS = {
    "drop": {"p", "dir", "ids", "from", "until", "from_sync", "until_sync"},
    "delay": {"us", "every", "from", "until", "from_sync", "until_sync"},
    "corrupt": {"at", "sync", "every", "mode", "node", "from", "until"},
    "freeze": {"joint", "at", "sync", "until"},
    "fault": {"node", "at", "sync", "code"},
    "die": {"at", "sync", "status"},
}
_ID_NAMES = {
    "sync": lambda n: [0x080], "nmt": lambda n: [0x000], "rpdo1": lambda n: [0x200 + n],
    "tpdo1": lambda n: [0x180 + n], "tpdo2": lambda n: [0x280 + n], "emcy": lambda n: [0x080 + n],
    "heartbeat": lambda n: [0x700 + n], "sdo": lambda n: [0x580 + n, 0x600 + n],
}


class FaultSpecError(UserError):
    """An ``--inject`` specification that cannot be understood."""


@dataclass
class Injection:
    """One parsed ``--inject`` specification and what it did so far."""

    kind: str
    spec: str
    # trigger (one-shot: at_s / at_sync; periodic: every) and window
    at_s: float | None = None
    at_sync: int | None = None
    every: int | None = None
    from_s: float | None = None
    until_s: float | None = None
    from_sync: int | None = None
    until_sync: int | None = None
    # parameters
    fraction: float = 0.0
    received: bool = False
    sent: bool = False
    ids: frozenset[int] | None = None
    delay_s: float = 0.0
    mode: str = "length"
    node: int | None = None
    joint: int | None = None  # 0-based index into the emulated nodes
    code: int = DEFAULT_FAULT_CODE
    status: int = POWER_LOSS_EXIT_STATUS
    # what happened
    fired: int = 0
    frames: int = 0  # frames dropped / corrupted / delayed
    first_s: float | None = None
    last_s: float | None = None
    done: bool = False
    active: bool = False  # freeze: the encoder is frozen now

    @property
    def one_shot(self) -> bool:
        return self.every is None and (self.at_s is not None or self.at_sync is not None)

    def in_window(self, k: int, t: float) -> bool:
        t += TIME_SLACK_S
        return ((self.from_s is None or t >= self.from_s) and (self.until_s is None or t < self.until_s)
                and (self.from_sync is None or k >= self.from_sync)
                and (self.until_sync is None or k < self.until_sync))

    def due(self, k: int, t: float) -> bool:
        """Whether this SYNC (index ``k``, time ``t``) fires the trigger; one-shots fire once."""
        if self.every is not None:
            return k % self.every == 0 and self.in_window(k, t)
        if self.done:
            return False
        if (self.at_s is not None and t + TIME_SLACK_S >= self.at_s) or (self.at_sync is not None and k >= self.at_sync):
            self.done = True
            return True
        return False

    def note(self, t: float, frames: int = 0) -> None:
        self.fired += 1
        self.frames += frames
        if self.first_s is None:
            self.first_s = t
        self.last_s = t

    def to_dict(self) -> dict:
        out = {"spec": self.spec, "kind": self.kind, "fired": self.fired, "first_s": self.first_s,
               "last_s": self.last_s}
        if self.kind in ("drop", "corrupt", "delay"):
            out["frames"] = self.frames
        return out

    def describe(self) -> str:
        when = []
        if self.at_s is not None:
            when.append(f"at {self.at_s:g} s")
        if self.at_sync is not None:
            when.append(f"at SYNC {self.at_sync}")
        if self.every is not None:
            when.append(f"every {self.every} SYNC")
        if self.from_s is not None:
            when.append(f"from {self.from_s:g} s")
        if self.until_s is not None:
            when.append(f"until {self.until_s:g} s")
        if self.from_sync is not None:
            when.append(f"from SYNC {self.from_sync}")
        if self.until_sync is not None:
            when.append(f"until SYNC {self.until_sync}")
        when_text = (" " + " ".join(when)) if when else ""
        if self.kind == "drop":
            direction = "received and sent" if self.received and self.sent else ("received" if self.received else "sent")
            ids = "all frames" if self.ids is None else f"{len(self.ids)} identifier(s)"
            return f"drop {self.fraction:.3g} of {direction} frames ({ids}){when_text}"
        if self.kind == "delay":
            return f"delay the frames of each SYNC by {self.delay_s * 1e6:.0f} us{when_text}"
        if self.kind == "corrupt":
            who = "every drive" if self.node is None else f"drive {self.node}"
            return f"corrupt ({self.mode}) the synchronous TPDOs of {who}{when_text}"
        if self.kind == "freeze":
            return f"freeze the encoder of joint {self.joint + 1}{when_text}"
        if self.kind == "fault":
            return f"fault drive {self.node} with EMCY 0x{self.code:04X} ({emcy_meaning(self.code)}){when_text}"
        return f"power loss (exit status {self.status}){when_text}"


@dataclass
class SyncActions:
    """What a SYNC must do besides the normal cycle (see :meth:`FaultPlan.at_sync`)."""

    die: Injection | None = None
    faults: list[Injection] = field(default_factory=list)
    freeze: list[Injection] = field(default_factory=list)  # start freezing now
    thaw: list[Injection] = field(default_factory=list)  # stop freezing now
    corrupt: list[Injection] = field(default_factory=list)
    delay: Injection | None = None


class FaultPlan:
    """The injections of one run; see the module docstring."""

    def __init__(self, injections: Iterable[Injection], *, seed: int = 0):
        self.injections = list(injections)
        self.seed = int(seed)
        self._rngs: dict[tuple[str, int], random.Random] = {}
        self._drops_rx = [i for i in self.injections if i.kind == "drop" and i.received]
        self._drops_tx = [i for i in self.injections if i.kind == "drop" and i.sent]
        self._at_sync = [i for i in self.injections if i.kind in ("delay", "corrupt", "freeze", "fault", "die")]
        self._timed = [i for i in self.injections if i.kind in ("fault", "die") and i.at_s is not None]

    # ------------------------------------------------------------------ parsing

    @classmethod
    def parse(cls, specs: Iterable[str], *, seed: int = 0, node_ids: Iterable[int] = (1, 2, 3, 4)) -> "FaultPlan":
        """The plan of ``--inject`` strings; :class:`FaultSpecError` says what is wrong."""
        nodes = tuple(node_ids)
        return cls([_parse_one(s, nodes) for s in specs], seed=seed)

    def __bool__(self) -> bool:
        return bool(self.injections)

    @property
    def drops_received(self) -> bool:
        return bool(self._drops_rx)

    @property
    def acts_on_sent(self) -> bool:
        return bool(self._drops_tx)

    @property
    def acts_at_sync(self) -> bool:
        return bool(self._at_sync)

    @property
    def acts_between_syncs(self) -> bool:
        return bool(self._timed)

    # ------------------------------------------------------------------ hooks

    def _rng(self, purpose: str, cob_id: int) -> random.Random:
        key = (purpose, cob_id)
        rng = self._rngs.get(key)
        if rng is None:
            rng = self._rngs[key] = random.Random(f"{self.seed}:{purpose}:{cob_id}")
        return rng

    def drop_received(self, cob_id: int, k: int, t: float) -> bool:
        """Whether to drop a received frame (SYNC count so far ``k``, time ``t``)."""
        for inj in self._drops_rx:
            if (inj.ids is None or cob_id in inj.ids) and inj.in_window(k, t):
                if self._rng("rx", cob_id).random() < inj.fraction:
                    inj.note(t, 1)
                    return True
        return False

    def at_sync(self, k: int, t: float) -> SyncActions | None:
        """What SYNC ``k`` (1-based) at time ``t`` must do; None when nothing."""
        acts = None
        for inj in self._at_sync:
            kind = inj.kind
            if kind == "freeze":
                if inj.active:
                    if inj.until_s is not None and t + TIME_SLACK_S >= inj.until_s:
                        inj.active = False
                        acts = acts or SyncActions()
                        acts.thaw.append(inj)
                    continue
                if inj.due(k, t):
                    inj.active = True
                    inj.note(t)
                    acts = acts or SyncActions()
                    acts.freeze.append(inj)
                continue
            if kind == "delay":
                if (inj.every is None or k % inj.every == 0) and inj.in_window(k, t):
                    acts = acts or SyncActions()
                    acts.delay = inj
                continue
            if not inj.due(k, t):
                continue
            acts = acts or SyncActions()
            if kind == "die":
                inj.note(t)
                acts.die = inj
            elif kind == "fault":
                inj.note(t)
                acts.faults.append(inj)
            else:
                acts.corrupt.append(inj)
        return acts

    def due_between_syncs(self, t: float) -> list[Injection]:
        """Time-triggered drive faults and power losses due at ``t`` (real time, no SYNC)."""
        due = []
        for inj in self._timed:
            if not inj.done and t + TIME_SLACK_S >= inj.at_s:
                inj.done = True
                inj.note(t)
                due.append(inj)
        return due

    def outgoing(self, frames: list[tuple[int, bytes]], k: int, t: float,
                 corrupt: list[tuple[Injection, frozenset[int]]] = ()) -> list[tuple[int, bytes]]:
        """``frames`` as they go on the bus: corrupted where ``corrupt`` says (injection, the
        identifiers it hits), then dropped where a ``dir=tx`` drop hits them."""
        if corrupt:
            out = []
            for cob_id, data in frames:
                for inj, ids in corrupt:
                    if cob_id in ids:
                        data = self._corrupt(inj, cob_id, data)
                        inj.note(t, 1)
                out.append((cob_id, data))
            frames = out
        if self._drops_tx:
            kept = []
            for cob_id, data in frames:
                for inj in self._drops_tx:
                    if (inj.ids is None or cob_id in inj.ids) and inj.in_window(k, t):
                        if self._rng("tx", cob_id).random() < inj.fraction:
                            inj.note(t, 1)
                            break
                else:
                    kept.append((cob_id, data))
            frames = kept
        return frames

    def _corrupt(self, inj: Injection, cob_id: int, data: bytes) -> bytes:
        if inj.mode == "garbage":
            rng = self._rng("garbage", cob_id)
            return bytes(rng.getrandbits(8) for _ in range(len(data)))
        return data[:-1] if len(data) == 8 else data + b"\0"

    # ------------------------------------------------------------------ report

    def report(self) -> list[dict]:
        return [i.to_dict() for i in self.injections]

    def describe(self) -> list[str]:
        return [i.describe() for i in self.injections]


# ---------------------------------------------------------------------- parsing helpers


def _parse_one(spec: str, node_ids: tuple[int, ...]) -> Injection:
    text = spec.strip()
    kind, _, rest = text.partition(":")
    kind = kind.strip().lower()
    if kind not in _KEYS:
        raise FaultSpecError(f"--inject {spec!r}: unknown kind '{kind}'; use one of "
                             f"{', '.join(sorted(_KEYS))} (see edcal emulate --help)")
    params: dict[str, str] = {}
    for item in filter(None, (p.strip() for p in rest.split(","))):
        key, eq, value = item.partition("=")
        key = key.strip().lower()
        if not eq or not value.strip():
            raise FaultSpecError(f"--inject {spec!r}: '{item}' is not key=value")
        if key not in _KEYS[kind]:
            raise FaultSpecError(f"--inject {spec!r}: '{key}' is not a parameter of {kind}; "
                                 f"it takes {', '.join(sorted(_KEYS[kind]))}")
        if key in params:
            raise FaultSpecError(f"--inject {spec!r}: '{key}' given twice")
        params[key] = value.strip()
    inj = Injection(kind=kind, spec=text)
    p = _Params(spec, params)
    inj.at_s = p.seconds("at")
    inj.at_sync = p.count("sync")
    inj.every = p.count("every")
    inj.from_s = p.seconds("from")
    inj.until_s = p.seconds("until")
    inj.from_sync = p.count("from_sync")
    inj.until_sync = p.count("until_sync")
    if inj.from_s is not None and inj.until_s is not None and inj.until_s <= inj.from_s:
        raise FaultSpecError(f"--inject {spec!r}: until must be later than from")
    if kind == "drop":
        inj.fraction = p.fraction("p", required=True)
        direction = params.get("dir", "both").lower()
        if direction not in ("rx", "tx", "both"):
            raise FaultSpecError(f"--inject {spec!r}: dir must be rx, tx or both, not '{direction}'")
        inj.received = direction in ("rx", "both")
        inj.sent = direction in ("tx", "both")
        if "ids" in params:
            inj.ids = _parse_ids(spec, params["ids"], node_ids)
    elif kind == "delay":
        us = p.number("us", required=True)
        if not 0 < us <= 10e6:
            raise FaultSpecError(f"--inject {spec!r}: us must be > 0 and at most 10 s (10000000), not {us:g}")
        inj.delay_s = us * 1e-6
    elif kind == "corrupt":
        _require_trigger(spec, inj, periodic=True)
        inj.mode = params.get("mode", "length").lower()
        if inj.mode not in ("length", "garbage"):
            raise FaultSpecError(f"--inject {spec!r}: mode must be length or garbage, not '{inj.mode}'")
        if "node" in params:
            inj.node = p.node(node_ids)
    elif kind == "freeze":
        _require_trigger(spec, inj, periodic=False)
        joint = p.count("joint")
        if joint is None or joint > len(node_ids):
            raise FaultSpecError(f"--inject {spec!r}: joint=J is required, J from 1 to {len(node_ids)}")
        inj.joint = joint - 1
    elif kind == "fault":
        _require_trigger(spec, inj, periodic=False)
        if "node" not in params:
            raise FaultSpecError(f"--inject {spec!r}: node=N is required (one of {list(node_ids)})")
        inj.node = p.node(node_ids)
        if "code" in params:
            code = p.integer("code")
            if not 0 < code <= 0xFFFF:
                raise FaultSpecError(f"--inject {spec!r}: code must be an EMCY error code 0x0001..0xFFFF")
            inj.code = code
    else:  # die
        _require_trigger(spec, inj, periodic=False)
        if "status" in params:
            status = p.integer("status")
            if not 1 <= status <= 255:
                raise FaultSpecError(f"--inject {spec!r}: status must be 1..255")
            inj.status = status
    return inj


def _require_trigger(spec: str, inj: Injection, *, periodic: bool) -> None:
    given = [k for k, v in (("at", inj.at_s), ("sync", inj.at_sync), ("every", inj.every)) if v is not None]
    allowed = "at=T, sync=N or every=N" if periodic else "at=T or sync=N"
    if inj.every is not None and not periodic:
        raise FaultSpecError(f"--inject {spec!r}: {inj.kind} fires once: use {allowed}")
    if len(given) != 1:
        raise FaultSpecError(f"--inject {spec!r}: {inj.kind} needs exactly one of {allowed}")


def _parse_ids(spec: str, text: str, node_ids: tuple[int, ...]) -> frozenset[int]:
    ids: set[int] = set()
    for part in filter(None, (x.strip() for x in text.split("+"))):
        name = part.lower()
        if name in _ID_NAMES:
            for n in node_ids:
                ids.update(_ID_NAMES[name](n))
            continue
        lo_text, dash, hi_text = part.partition("-")
        try:
            lo = int(lo_text, 0)
            hi = int(hi_text, 0) if dash else lo
        except ValueError:
            raise FaultSpecError(
                f"--inject {spec!r}: ids '{part}' is neither an identifier (0x281), a range "
                f"(0x281-0x284) nor a name ({', '.join(sorted(_ID_NAMES))})") from None
        if not 0 <= lo <= hi <= 0x7FF:
            raise FaultSpecError(f"--inject {spec!r}: ids '{part}' must be 11-bit identifiers, low-high")
        ids.update(range(lo, hi + 1))
    if not ids:
        raise FaultSpecError(f"--inject {spec!r}: ids is empty")
    return frozenset(ids)


class _Params:
    def __init__(self, spec: str, params: dict[str, str]):
        self.spec = spec
        self.params = params

    def _fail(self, key: str, what: str) -> FaultSpecError:
        return FaultSpecError(f"--inject {self.spec!r}: {key} must be {what}, not '{self.params[key]}'")

    def number(self, key: str, required: bool = False) -> float | None:
        if key not in self.params:
            if required:
                raise FaultSpecError(f"--inject {self.spec!r}: {key}= is required")
            return None
        try:
            value = float(self.params[key])
        except ValueError:
            raise self._fail(key, "a number") from None
        if value != value or value in (float("inf"), float("-inf")):
            raise self._fail(key, "a finite number")
        return value

    def seconds(self, key: str) -> float | None:
        value = self.number(key)
        if value is not None and value < 0:
            raise self._fail(key, "a time >= 0 [s]")
        return value

    def fraction(self, key: str, required: bool = False) -> float:
        value = self.number(key, required)
        if not 0.0 <= value <= 1.0:
            raise self._fail(key, "a fraction from 0 to 1")
        return value

    def integer(self, key: str) -> int:
        try:
            return int(self.params[key], 0)
        except ValueError:
            raise self._fail(key, "a whole number (decimal or 0x hex)") from None

    def count(self, key: str) -> int | None:
        if key not in self.params:
            return None
        value = self.integer(key)
        if value < 1:
            raise self._fail(key, "a whole number >= 1")
        return value

    def node(self, node_ids: tuple[int, ...]) -> int:
        value = self.integer("node")
        if value not in node_ids:
            raise self._fail("node", f"one of the emulated node ids {list(node_ids)}")
        return value
