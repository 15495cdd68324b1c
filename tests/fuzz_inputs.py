"""Property-based fuzzing of every bus input, shared by ``tests/test_fuzz_bus.py`` and ``bench/bench_fuzz.py``.

Payloads come from each input's own msgspec type (``msgspec.inspect``): structurally valid messages with
extreme values, then mutated: non-finite numbers in every spelling a JSON producer uses (``NaN``, ``Infinity``,
``-Infinity``, ``1e999``, ``-1e999``), wrong lengths, wrong types, unknown and missing fields, deep nesting,
truncation, random bytes and 1 MB payloads. ``FuzzStack`` drives all the nodes that take those inputs on the
in-process bus (gateway, controller, trajectory generator, FT estimator; the FRI gateway for ``gateway/resume``,
never started) and checks every input against the contract: a put or a confirming get is either rejected whole,
with one event that says why (the get's error reply the same reason), or accepted, with one warning event per
saturated value (the get's reply listing the same warnings); nothing raises out of a handler; the robot state
and the torque command stay finite and inside the torque limits; and the controller's effective config is the
fold of the accepted updates, in the order and at the steps the controller applies them.
"""

from __future__ import annotations

import copy
import functools
import json
import logging
import math
from dataclasses import dataclass, field

import msgspec
import msgspec.inspect as mi
import numpy as np
from hypothesis import strategies as st

from common.bounds import CONTROLLER_BOUNDS
from common.bus import LocalBus
from common.codec import decode
from common.config import StackConfig
from common.messages import (
    ControllerConfig,
    Event,
    FriResume,
    FtZero,
    JointTorqueCommand,
    Perturbation,
    PoseReference,
    RobotState,
    TrajectoryCancel,
    TrajectoryGoal,
    TrajectoryOverlay,
    WrenchCommand,
)
from common.robot_model import POSITION_LIMIT_RAD, TORQUE_LIMIT_NM

#: Relative key -> message type, for every input of the controller, trajectory, FT estimator and gateways.
INPUTS: dict[str, type] = {
    "controller/config": ControllerConfig,
    "controller/reference": PoseReference,
    "controller/wrench": WrenchCommand,
    "trajectory/goal": TrajectoryGoal,
    "trajectory/cancel": TrajectoryCancel,
    "trajectory/overlay": TrajectoryOverlay,
    "ft/zero": FtZero,
    "gateway/resume": FriResume,
    "sim/perturb": Perturbation,
}

#: Inputs whose get without a payload reads (the value in force, or an error reply saying an input is needed).
READABLE = {"controller/config", "controller/reference", "controller/wrench", "trajectory/goal", "trajectory/cancel",
            "trajectory/overlay"}

#: Keys taken only by put (no confirming get).
PUT_ONLY = {"sim/perturb"}

#: Event codes a rejection and a saturation are reported with.
REJECTION_CODES = {"rejected", "fri_resume_refused"}
WARNING_CODES = {"saturated", "goal_warning", "ft_warning"}
#: Events an input may cause besides its own verdict: a reference from elsewhere stops a running goal.
SIDE_EFFECT_CODES = {"controller/reference": {"preempted"}}


class Big(bytes):
    """A payload too large to print whole (hypothesis prints a failing case)."""

    def __repr__(self) -> str:
        return f"Big({len(self)} bytes: {bytes(self[:40])!r}...{bytes(self[-10:])!r})"


class Raw(str):
    """A JSON token written as is (``NaN``, ``1e999``): what a non-conforming producer sends."""


NON_FINITE = [Raw("NaN"), Raw("Infinity"), Raw("-Infinity"), Raw("1e999"), Raw("-1e999"), Raw("-NaN"), Raw("nan"),
              Raw("inf"), float("nan"), float("inf")]


def to_json(value) -> bytes:
    """JSON text of plain values, with ``Raw`` tokens verbatim and Python's own NaN/Infinity spellings for floats."""
    def enc(v) -> str:
        if isinstance(v, Raw):
            return str(v)
        if isinstance(v, dict):
            return "{" + ",".join(f"{json.dumps(str(k))}:{enc(x)}" for k, x in v.items()) + "}"
        if isinstance(v, list | tuple):
            return "[" + ",".join(enc(x) for x in v) + "]"
        return json.dumps(v)  # floats: repr, NaN and Infinity for non-finite ones

    return enc(value).encode()


# -- values from the message types ------------------------------------------------------------------

#: Float leaves come from this pool (one draw each: drawing arbitrary floats costs several times more), with the
#: field's own bound edges added; the ``random_float`` mutation puts an arbitrary finite float anywhere.
_FLOAT_POOL = [0.0, -0.0, 1.0, -1.0, 0.5, -0.5, 0.01, 0.1, 2.0, 3.0, 10.0, 100.0, 1000.0, 5000.0, 1e4, 1e6, 1e15,
               -1e15, 1e-300, 5e-324, -5e-324, 1e308, -1e308, 1.7976931348623157e308, 2.0**53 + 1, 3.14159, -3.14159,
               0.3, 0.7, 0.05, 60.0, 200.0, 1e-9, 7, -7, 0, 1]


def _floats(t: mi.FloatType) -> st.SearchStrategy:
    edges = [x for x in (t.ge, t.le, t.gt, t.lt) if x is not None]
    return st.sampled_from(_FLOAT_POOL + edges)


_QUATS = st.sampled_from([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [0.5, 0.5, 0.5, 0.5],
                          [0.9, 0.1, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0]])
_POSITIONS = st.sampled_from([[0.55, 0.0, 0.4], [0.5, 0.1, 0.4], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.02, 0.0, 0.0],
                              [0.6, -0.3, 0.2]])
_CHOICE = st.integers(0, 2**30 - 1)
_INTS = st.sampled_from([0, 0, 1, 5, 100, 10**6, 2**31, 2**63 - 1, 2**63, 2**64, 2**70, -1, -(2**63) - 1])
_STRINGS = st.sampled_from(["", "tcp", "link4", "link7", "tool", "g", "goal-1", "overlay-1", "scenario", "trajectory",
                            "x" * 300, "\u0000", "\ud800", "é", "lab/iiwa"])


def value_of(t: mi.Type) -> st.SearchStrategy:
    """Values of msgspec type ``t``, structurally valid, with extreme numbers."""
    match t:
        case mi.FloatType():
            return _floats(t)
        case mi.IntType():
            return _INTS
        case mi.BoolType():
            return st.booleans()
        case mi.StrType():
            return _STRINGS
        case mi.NoneType():
            return st.none()
        case mi.LiteralType():
            return st.sampled_from(list(t.values))
        case mi.UnionType():
            return st.one_of([value_of(x) for x in t.types])
        case mi.ListType():
            lo = t.min_length or 0
            hi = t.max_length if t.max_length is not None else lo + 8
            lists = st.lists(value_of(t.item_type), min_size=lo, max_size=hi)
            # Quaternions and positions that pass the first checks, so validation goes on to the deeper ones.
            plausible = {4: _QUATS, 3: _POSITIONS}.get(lo) if lo == hi else None
            return st.one_of(lists, plausible) if plausible is not None else lists
        case mi.StructType():
            return _struct(t)
    return st.none()


def _struct(t: mi.StructType) -> st.SearchStrategy:
    """Every required field and up to four optional ones (drawing all optional fields is slow and rarely deeper)."""
    required = {f.encode_name: value_of(f.type) for f in t.fields if f.required}
    optional = {f.encode_name: value_of(f.type) for f in t.fields if not f.required}
    names = sorted(optional)

    @st.composite
    def build(draw) -> dict:
        out = {name: draw(strategy) for name, strategy in required.items()}
        if names:
            # Up to four optional fields from one integer (a unique list is a filtered draw, several times slower).
            choice = draw(_CHOICE)
            for i in range(choice % 5):
                name = names[(choice >> (3 + 6 * i)) % len(names)]
                if name not in out:
                    out[name] = draw(optional[name])
        return out

    return build()


#: A valid message per input (as the README shows them): half the trees start from one, so that mutations of a
#: single value reach the checks behind the first ones (reachability, a spiral's ring spacing, a known body).
VALID: dict[type, list[dict]] = {
    ControllerConfig: [{"stiffness_translational_n_m": [800.0, 800.0, 800.0]}, {"damping_factor_nullspace": 0.7},
                       {"joint_limit_zone_rad": 0.3, "saturation_event_s": 1.0}, {"nullspace_target_rad": [0.0] * 7}],
    PoseReference: [{"pose_base": {"position_m": [0.55, 0.02, 0.4], "quat_wxyz": [0.0, 1.0, 0.0, 0.0]}},
                    {"pose_base": {"position_m": [0.5, 0.0, 0.45], "quat_wxyz": [0.0, 1.0, 0.0, 0.0]},
                     "twist_base": [0.01, 0.0, 0.0, 0.0, 0.0, 0.0]}],
    WrenchCommand: [{"wrench": [0.0, 0.0, -5.0, 0.0, 0.0, 0.0], "frame": "tool"}],
    TrajectoryGoal: [{"pose": {"position_m": [0.0, 0.02, 0.0], "quat_wxyz": [1.0, 0.0, 0.0, 0.0]},
                      "frame": "relative_base", "goal_id": "g"},
                     {"pose": {"position_m": [0.5, 0.05, 0.42], "quat_wxyz": [0.0, 1.0, 0.0, 0.0]}, "v_max_m_s": 0.1}],
    TrajectoryCancel: [{"goal_id": "g"}, {"motion": True, "overlays": True}, {}],
    TrajectoryOverlay: [{"kind": "spiral", "radius_m": 0.01, "speed_m_s": 0.01, "ring_spacing_m": 0.002},
                        {"kind": "circle", "radius_m": 0.01, "speed_m_s": 0.02, "frame": "tool", "fade_s": 0.2}],
    FtZero: [{"window_s": 0.05}, {"clear": True}],
    FriResume: [{"reason": "checked"}],
    Perturbation: [{"wrench": [0.0, 20.0, 0.0, 0.0, 0.0, 0.0], "duration_s": 0.01},
                   {"wrench": [5.0, 0.0, 0.0, 0.0, 0.0, 0.0], "body": "link4", "point_m": [0.0, 0.0, 0.05],
                    "frame": "body", "duration_s": 0.0}],
}


@functools.cache
def tree_of(message_type: type) -> st.SearchStrategy:
    """Trees of a message type: generated from its type, or a valid one; built once (building strategies costs
    more than drawing from them)."""
    return st.one_of(value_of(mi.type_info(message_type)), st.sampled_from(VALID[message_type]))


# -- mutations ----------------------------------------------------------------------------------------


def _paths(value, path=()) -> list[tuple]:
    """Every location in a tree of dicts and lists, the root included."""
    out = [path]
    if isinstance(value, dict):
        for k, v in value.items():
            out += _paths(v, (*path, k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            out += _paths(v, (*path, i))
    return out


def _get(value, path):
    for p in path:
        value = value[p]
    return value


def _set(value, path, new):
    if not path:
        return new
    parent = _get(value, path[:-1])
    parent[path[-1]] = new
    return value


MUTATIONS = ["none", "none", "none", "extreme", "extreme", "non_finite", "random_float", "wrong_length", "wrong_type",
             "unknown_field", "missing_field", "deep", "truncated", "bytes", "huge", "not_object"]
_SCALARS = st.none() | st.booleans() | st.floats(allow_nan=False) | st.integers() | st.text(max_size=10)
_ANY_JSON = st.one_of(_SCALARS, st.lists(_SCALARS, max_size=4), st.dictionaries(st.text(max_size=5), _SCALARS, max_size=3))
_FIELD_NAMES = st.text(min_size=1, max_size=12)
_DEPTHS = st.sampled_from([10, 100, 1000, 10000, 100000])
_NESTING = st.sampled_from([("[", "]"), ('{"a":', "}")])
_NON_FINITE = st.sampled_from(NON_FINITE)
_MUTATION = st.sampled_from(MUTATIONS)
_INDEX = st.integers(0, 2**16)
_GROW = st.integers(1, 10)


def _pick(draw, items: list):
    """One of ``items`` (strategies built per draw are slow: one fixed integer strategy serves every choice)."""
    return items[draw(_INDEX) % len(items)]



_HUGE_KINDS = ["array", "string", "whitespace", "unterminated", "brackets", "objects", "digits"]
_HUGE_FIELDS = ["wrench", "position_m", "source", "stiffness_translational_n_m", "window_s", "x"]


def _huge(draw) -> bytes:
    return Big(_huge_payload(_pick(draw, _HUGE_KINDS), _pick(draw, _HUGE_FIELDS)))


@functools.cache
def _huge_payload(kind: str, field_name: str) -> bytes:
    """About 1 MB: a huge array in a field, a huge string, whitespace, an unterminated string or nesting."""
    n = 1 << 20
    if kind == "array":
        return b'{"%s": [' % field_name.encode() + b",".join([b"1.5"] * (n // 4)) + b"]}"
    if kind == "string":
        return b'{"%s": "' % field_name.encode() + b"a" * n + b'"}'
    if kind == "whitespace":
        return b" " * n + b"{}"
    if kind == "unterminated":
        return b'{"source": "' + b"x" * n
    if kind == "brackets":
        return b"[" * (n // 2) + b"]" * (n // 2)
    if kind == "objects":
        return b'{"a":' * (n // 5) + b"1" + b"}" * (n // 5)
    return b'{"window_s": ' + b"9" * n + b"}"


@st.composite
def payloads(draw, message_type: type) -> bytes:
    """One payload for an input of ``message_type``: valid with extreme values, or mutated."""
    tree = copy.deepcopy(draw(tree_of(message_type)))  # mutated below: never the strategies' shared lists
    mutation = draw(_MUTATION)
    if mutation == "bytes":
        return draw(st.binary(max_size=200))
    if mutation == "huge":
        return _huge(draw)
    if mutation == "not_object":
        return to_json(draw(_ANY_JSON))
    paths = _paths(tree)
    path = _pick(draw, paths)
    target = _get(tree, path)
    if mutation == "non_finite":
        floats = [p for p in paths if isinstance(_get(tree, p), float | int) and not isinstance(_get(tree, p), bool)]
        tree = _set(tree, _pick(draw, floats) if floats else path, draw(_NON_FINITE))
    elif mutation == "random_float":
        tree = _set(tree, path, draw(st.floats(allow_nan=False, allow_infinity=False)))
    elif mutation == "extreme":
        numbers = [p for p in paths if isinstance(_get(tree, p), float | int) and not isinstance(_get(tree, p), bool)]
        tree = _set(tree, _pick(draw, numbers) if numbers else path, _pick(draw, _FLOAT_POOL))
    elif mutation == "wrong_length":
        lists = [p for p in paths if isinstance(_get(tree, p), list)]
        if lists:
            where = _pick(draw, lists)
            items = _get(tree, where)
            grow = draw(_GROW) if not items or draw(st.booleans()) else 0
            _set(tree, where, items + (items[:1] or [1.0]) * grow if grow else items[: draw(_INDEX) % len(items)])
    elif mutation == "wrong_type":
        other = draw(_ANY_JSON)
        tree = _set(tree, path, other if type(other) is not type(target) else [other])
    elif mutation == "unknown_field":
        dicts = [p for p in paths if isinstance(_get(tree, p), dict)]
        _get(tree, _pick(draw, dicts))[draw(_FIELD_NAMES)] = draw(_ANY_JSON)
    elif mutation == "missing_field":
        dicts = [p for p in paths if isinstance(_get(tree, p), dict) and _get(tree, p)]
        if dicts:
            d = _get(tree, _pick(draw, dicts))
            del d[_pick(draw, sorted(d))]
    elif mutation == "deep":
        depth = draw(_DEPTHS)
        opener, closer = draw(_NESTING)
        tree = _set(tree, path, Raw(opener * depth + "1" + closer * depth))
    text = to_json(tree)
    if mutation == "truncated" and text:
        text = text[: draw(_INDEX) % len(text)]
    return Big(text) if len(text) > 10_000 else text


# -- the stack under fuzz -------------------------------------------------------------------------


def _controller_fields() -> list[str]:
    return [f for f in ControllerConfig.__struct_fields__ if f not in ("seq", "stamp_ns", "source")]


def expected_value(name: str, value):
    """A config field as the controller must hold it: bounded fields saturated to their maximum, the nullspace
    target into the joint limits."""
    if name == "nullspace_target_rad" and value is not None:
        return [float(np.clip(v, -limit, limit)) for v, limit in zip(value, POSITION_LIMIT_RAD, strict=True)]
    bound = CONTROLLER_BOUNDS.get(name)
    if bound is None:
        return value
    if isinstance(value, list):
        return [float(min(v, bound.maximum)) for v in value]
    return float(min(value, bound.maximum))


@dataclass
class Outcome:
    cases: int = 0
    rejected: int = 0
    saturated: int = 0
    accepted: int = 0
    failures: list[str] = field(default_factory=list)


class FuzzStack:
    """Every node that takes a fuzzed input, on one ``LocalBus``, stepped in lockstep by the test."""

    def __init__(self, config: StackConfig | None = None) -> None:
        from services.composed import ComposedStack
        from services.ft_estimator.node import FtEstimatorNode
        from services.gateway.fri_node import FriGatewayNode
        from tests.procs import free_port

        base = config or StackConfig()
        # Fewer inverse-kinematics checks per goal than the default 12: the checks run, only the fuzz runs faster.
        config = msgspec.structs.replace(
            base,
            gateway=msgspec.structs.replace(base.gateway, lockstep_participants=["trajectory", "ft_estimator"]),
            trajectory=msgspec.structs.replace(base.trajectory, ik_check_points=2),
            fri=msgspec.structs.replace(base.fri, bind_address="127.0.0.1", port=free_port()),
        )
        self.stack = ComposedStack(config, record=())
        self.bus, self.keys = self.stack.bus, self.stack.keys
        self.ft = FtEstimatorNode(self.bus, config, pin_model=self.stack.controller.core.law.model)
        # The FRI gateway for its resume input only, on a bus of its own (the sim gateway is this stack's robot); its
        # UDP loop is never started.
        self.fri_bus = LocalBus()
        self.fri = FriGatewayNode(self.fri_bus, config)
        self._log = logging.getLogger("events")
        self._log_was_disabled, self._log.disabled = self._log.disabled, True  # millions of lines otherwise
        self.events: list[Event] = []
        self.states: list[RobotState] = []
        self.commands: list[JointTorqueCommand] = []
        self.bus.subscribe(self.keys.events, lambda k, p: self.events.append(decode(p, Event)))
        self.fri_bus.subscribe(self.keys.events, lambda k, p: self.events.append(decode(p, Event)))
        self.bus.subscribe(self.keys.state, lambda k, p: self.states.append(decode(p, RobotState)))
        self.bus.subscribe(self.keys.command, lambda k, p: self.commands.append(decode(p, JointTorqueCommand)))
        self.seq = 0
        self.stack.run_lockstep(0)  # state 0: every core has seen the robot
        # The model of the controller's config: accepted updates wait for a state with a greater seq.
        self.config_expected = msgspec.to_builtins(self.stack.controller.core.effective_config())
        self._config_pending: list[dict] = []

    def close(self) -> None:
        self._log.disabled = self._log_was_disabled
        self.fri.stop()
        self.fri_bus.close()
        self.stack.close()

    def key(self, rel: str) -> str:
        return f"{self.keys.prefix}/{rel}"

    def send(self, rel: str, payload: bytes, by_get: bool, outcome: Outcome) -> None:
        """Send one input and check its outcome against the contract; a handler's exception propagates."""
        outcome.cases += 1
        key = self.key(rel)
        bus = self.fri_bus if rel == "gateway/resume" else self.bus
        before = len(self.events)
        if by_get and not (not payload and rel in READABLE) and rel not in PUT_ONLY:
            replies = bus.get(key, payload=payload)
            new = self.events[before:]
            if len(replies) != 1:
                outcome.failures.append(f"{rel}: {len(replies)} replies to a get")
                return
            _, reply, ok = replies[0]
            self._check(rel, payload, new, outcome, reply=reply, ok=ok)
        else:
            bus.put(key, payload)
            self._check(rel, payload, self.events[before:], outcome)

    def _check(self, rel: str, payload: bytes, new: list[Event], outcome: Outcome, reply: bytes | None = None,
               ok: bool | None = None) -> None:
        rejections = [e for e in new if e.code in REJECTION_CODES]
        warnings = [e for e in new if e.code in WARNING_CODES]
        others = [e for e in new if e not in rejections and e not in warnings
                  and e.code not in SIDE_EFFECT_CODES.get(rel, ())]
        where = f"{rel} {payload[:120]!r}"
        if others:
            outcome.failures.append(f"{where}: unexpected events {[(e.code, e.message) for e in others]}")
        if rejections:
            outcome.rejected += 1
            if len(rejections) != 1 or warnings:
                outcome.failures.append(f"{where}: rejected with {len(rejections)} rejections and {len(warnings)} warnings")
            if ok is True:
                outcome.failures.append(f"{where}: accepted by the get but rejected on events")
            if ok is False and reply.decode() not in rejections[0].message:
                outcome.failures.append(f"{where}: reply {reply!r} is not the event's reason {rejections[0].message!r}")
            if not rejections[0].message:
                outcome.failures.append(f"{where}: rejected without a reason")
            return
        if ok is False:
            outcome.failures.append(f"{where}: error reply {reply!r} without a rejection event")
            return
        if ok is True:
            answer = json.loads(reply)
            if answer.get("warnings", []) != [e.message for e in warnings]:
                outcome.failures.append(f"{where}: reply warnings {answer.get('warnings')} != events "
                                        f"{[e.message for e in warnings]}")
        outcome.saturated += bool(warnings)
        outcome.accepted += not warnings
        if rel == "controller/config":
            self._config_pending.append(json.loads(payload) if payload.strip() else {})

    def step(self, outcome: Outcome) -> None:
        """One lockstep step; the state and command must stay finite and the command inside the torque limits."""
        self.seq += 1
        applied, still = [], []
        for update in self._config_pending:
            (applied if update.get("seq", 0) < self.seq or update.get("seq", 0) == 0 else still).append(update)
        self._config_pending = still
        for update in applied:
            for name in _controller_fields():
                if update.get(name) is not None:
                    self.config_expected[name] = expected_value(name, update[name])
        self.stack.run_lockstep(self.seq)
        state, command = self.states[-1], self.commands[-1]
        if state.seq != self.seq or command.seq != self.seq:
            outcome.failures.append(f"step {self.seq}: state {state.seq}, command {command.seq}: the loop stalled")
        if not all(math.isfinite(v) for v in (*state.q_rad, *state.dq_rad_s, *command.tau_nm)):
            outcome.failures.append(f"step {self.seq}: non-finite state or command")
        if np.any(np.abs(command.tau_nm) > TORQUE_LIMIT_NM):
            outcome.failures.append(f"step {self.seq}: torque {command.tau_nm} beyond the limits")

    def check_config(self, outcome: Outcome) -> None:
        """The controller's effective config (a get on ``controller/config``) is the fold of the accepted updates."""
        (_, reply, ok), = self.bus.get(self.key("controller/config"))
        effective = json.loads(reply)
        for name in _controller_fields():
            if effective.get(name) != self.config_expected.get(name):
                outcome.failures.append(f"config {name}: {effective.get(name)!r} in force, "
                                        f"{self.config_expected.get(name)!r} expected")

