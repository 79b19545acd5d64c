"""The controller contract, its typed state and handover, and the registry of algorithms by name.

Every controller is vectorised over a leading patient axis of length N (the in-process runner
drives many patients; the controller process uses N = 1) and is chosen by name. `Controller` lists
every method the controller process (`controller.node`) and `mcps audit` call; `BaseController`
gives each a sensible default, so a plug-in needs `step` and `parameters` and nothing else.

State travels between controllers of one algorithm (an active controller and its standby) as a
versioned msgspec Struct, tagged `"<algorithm>/<version>"`: in `ControllerState` as a plain JSON
object (`internal_state`) beside its tag (`state_schema`). `decode_state` turns it back into the
algorithm's own Struct and refuses any other schema or version with `StateMismatch`. A switch
between algorithms goes through `Handover` (the internal Schnider model, the baseline E0, the last
rate), never through another class's attributes.
"""
from __future__ import annotations

import importlib
import importlib.util
import inspect
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any, ClassVar, Final, NamedTuple, Protocol, TypeVar, runtime_checkable

import msgspec
import numpy as np

from controller.targeting import EffectSiteTargeting
from mcps.core.errors import McpsError
from mcps.core.messages import Mode, Modes
from mcps.core.net import DEFAULT_DT_S
from mcps.core.pkpd import DEFAULT_CONCENTRATION_MG_PER_ML, DEFAULT_MAX_RATE_ML_PER_H, PatientTraits, ml_per_h_to_mg_per_s

__all__ = [
    "BaseController", "Command", "Controller", "ControllerError", "ControllerSetup", "Handover", "Mode", "Modes",
    "Observation", "State", "StateMismatch", "UnknownController", "UnknownParameter", "Unsupported", "available",
    "create", "decode_state", "encode_state", "load_plugin", "register", "state_schema", "switch_algorithm",
]

# Table 2 of the seed paper (from its reference [18]): the population's average Hill PD, which the model-based
# controller inverts, and the placeholders of a patient built from a record (its PK model does not use them)
AVERAGE_PD: Final = MappingProxyType({"emax_bis": 87.5, "gamma": 2.69, "ce50_ug_per_ml": 4.92})
AVERAGE_E0_BIS: Final = 93.0  # the awake BIS placeholder of a patient built from a record


class ControllerError(McpsError, ValueError):
    """A controller that cannot be built or run as asked."""


class UnknownController(ControllerError):
    def __init__(self, name: str) -> None:
        self.algorithm = name
        super().__init__(f"unknown controller {name!r}; available: {', '.join(available())}")


class UnknownParameter(ControllerError):
    def __init__(self, name: str, unknown: list[str], accepted: list[str]) -> None:
        self.algorithm, self.unknown = name, unknown
        super().__init__(f"controller {name!r} has no parameter {', '.join(map(repr, unknown))}; "
                         f"it takes: {', '.join(accepted) or 'none'}")


class Unsupported(ControllerError):
    """An operation the algorithm does not have (e.g. a BIS target for TCI), with the reason."""

    def __init__(self, algorithm: str, operation: str, reason: str) -> None:
        self.algorithm, self.operation, self.reason = algorithm, operation, reason
        super().__init__(f"{algorithm}: {operation} is not supported: {reason}")


class StateMismatch(ControllerError):
    """A state of another algorithm, or of another version of this one, or one that does not decode."""

    def __init__(self, expected: str, got: str, reason: str = "") -> None:
        self.expected, self.got = expected, got
        super().__init__(f"controller state {got!r} refused: expected {expected!r}" + (f" ({reason})" if reason else ""))


class PluginError(ControllerError):
    def __init__(self, plugin: str, reason: str) -> None:
        super().__init__(f"controller plug-in {plugin!r} could not be loaded: {reason}")


class Observation(NamedTuple):
    """What a controller sees at one sample: t_s, measured BIS, its validity, and the infusion the
    pump reports as delivered over the previous sample period (average mg/s). (A NamedTuple: built
    every sample, and immutable at a tenth of a frozen dataclass's construction cost.)"""

    t_s: float
    bis: np.ndarray
    bis_valid: np.ndarray
    delivered_mg_per_s: np.ndarray


class Command(NamedTuple):
    """A controller's decision: the infusion rate to ask for, its internal signals for display, and its mode
    (one of `Modes`)."""

    rate_mg_per_s: np.ndarray
    target_ce_ug_per_ml: np.ndarray
    model_ce_ug_per_ml: np.ndarray
    innovation_ug_per_ml: np.ndarray
    mode: Mode = Modes.CLOSED_LOOP


@dataclass(frozen=True)
class ControllerSetup:
    """What every controller is built from: the patients' demographics (for the internal PK model),
    the sample time and the pump's maximum rate."""

    patients: tuple[PatientTraits, ...]
    dt_s: float = DEFAULT_DT_S
    max_rate_mg_per_s: float = ml_per_h_to_mg_per_s(DEFAULT_MAX_RATE_ML_PER_H, DEFAULT_CONCENTRATION_MG_PER_ML)

    def __post_init__(self) -> None:
        if not self.patients:
            raise ControllerError("a controller needs at least one patient")
        if not (self.dt_s > 0):
            raise ControllerError(f"sample time must be positive, got {self.dt_s!r}")
        if not (self.max_rate_mg_per_s > 0):
            raise ControllerError(f"maximum rate must be positive, got {self.max_rate_mg_per_s!r}")


class State(msgspec.Struct, frozen=True, forbid_unknown_fields=True, tag_field="schema"):
    """Base of every algorithm's state: one patient (N = 1), named fields, tagged "<algorithm>/<version>"."""


S = TypeVar("S", bound=State)


def state_schema(t: type[State] | State) -> str:
    """The tag of a state type (or of a state): "<algorithm>/<version>"."""
    tag = (t if isinstance(t, type) else type(t)).__struct_config__.tag
    assert isinstance(tag, str), "every State subclass is declared with tag='<algorithm>/<version>'"
    return tag


def encode_state(state: State) -> tuple[dict[str, Any], str]:
    """(JSON object, schema tag) as `ControllerState.internal_state` and `.state_schema` carry it."""
    obj = msgspec.to_builtins(state)
    assert isinstance(obj, dict)
    return obj, state_schema(state)


def decode_state(t: type[S], schema: str, obj: object) -> S:
    """The state a peer published, as `t`; StateMismatch for another schema or version, or a bad object."""
    want = state_schema(t)
    if schema != want:
        raise StateMismatch(want, schema)
    try:
        return msgspec.convert(obj, t)
    except msgspec.ValidationError as e:
        raise StateMismatch(want, schema, str(e)) from None


@dataclass(frozen=True)
class Handover:
    """What a controller hands to the next algorithm for a bumpless switch (arrays over the N patients):
    the internal Schnider model x (N, 4) in ug/mL (compartment concentrations, Ce last), the measured
    baseline E0 (N,) or None before the first valid BIS, the last requested rate (N,) in mg/s, and the
    algorithm's own state (N = 1 only), which a controller of the same algorithm takes whole."""

    model_x_ug_per_ml: np.ndarray
    e0_bis: np.ndarray | None
    last_rate_mg_per_s: np.ndarray
    state: State | None = None


@runtime_checkable
class Controller(Protocol):
    """Everything the controller process and `mcps audit` call on a controller."""

    name: ClassVar[str]
    target_bis: float | None  # the BIS target; None when the algorithm has none (TCI)

    def step(self, obs: Observation) -> Command: ...

    def parameters(self) -> dict[str, Any]:
        """Exactly the constructor's keyword arguments (None included): `create(name, setup,
        **c.parameters())` rebuilds an equal controller."""
        ...

    def set_target_bis(self, bis: float) -> None: ...

    def set_target_ce(self, ce_ug_per_ml: float) -> None: ...

    def warm_start(self, delivered_mg_per_s: np.ndarray, e0_bis: float | None) -> None:
        """Join a case under way: the pump's delivered history (one average rate per sample) and the
        monitor's awake baseline, if known."""
        ...

    def export_state(self) -> State | None:
        """The state after the last sample (N = 1) for a standby; None while there is none worth tracking."""
        ...

    def import_state(self, state: State) -> None:
        """Take the active controller's state; StateMismatch if it is not this algorithm's."""
        ...

    def decode_state(self, schema: str, obj: object) -> State: ...

    def handover(self) -> Handover: ...

    def take_over(self, h: Handover) -> None: ...


class BaseController:
    """Defaults of the contract: an internal Schnider model (`self.law`, advanced by the subclass's step
    with the delivered infusion), E0 and last rate for the handover, no BIS/Ce target operations, no state.
    A subclass sets `state_type` (its State Struct) to take part in standby tracking."""

    name: ClassVar[str]
    state_type: ClassVar[type[State] | None] = None
    target_bis: float | None = None  # None: no BIS target (an algorithm with one sets it per instance)

    def __init__(self, setup: ControllerSetup) -> None:
        self.setup = setup
        self.law = EffectSiteTargeting(setup.patients, setup.dt_s, setup.max_rate_mg_per_s)
        self.e0: np.ndarray | None = None
        self.last_rate = np.zeros(len(setup.patients))

    def step(self, obs: Observation) -> Command:
        raise NotImplementedError

    def parameters(self) -> dict[str, Any]:
        return {}

    def set_target_bis(self, bis: float) -> None:
        raise Unsupported(self.name, "a BIS target", "this algorithm has no BIS target")

    def set_target_ce(self, ce_ug_per_ml: float) -> None:
        raise Unsupported(self.name, "an effect-site target", "this algorithm has no effect-site target")

    def warm_start(self, delivered_mg_per_s: np.ndarray, e0_bis: float | None = None) -> None:
        self.law.replay(delivered_mg_per_s)
        if e0_bis is not None:
            self.e0 = np.full(len(self.setup.patients), float(e0_bis))

    def export_state(self) -> State | None:
        return None

    def import_state(self, state: State) -> None:
        raise StateMismatch(state_schema(self.state_type) if self.state_type else f"{self.name}: none",
                            state_schema(state))

    def decode_state(self, schema: str, obj: object) -> State:
        if self.state_type is None:
            raise StateMismatch(f"{self.name}: none", schema, "this algorithm keeps no state for a standby")
        return decode_state(self.state_type, schema, obj)

    def _own(self, state: State, t: type[S]) -> S:
        """`state` as this algorithm's own type, or StateMismatch."""
        if not isinstance(state, t):
            raise StateMismatch(state_schema(t), state_schema(state))
        return state

    def handover(self) -> Handover:
        own = self.export_state() if len(self.setup.patients) == 1 else None
        return Handover(self.law.x.copy(), None if self.e0 is None else self.e0.copy(), self.last_rate.copy(), own)

    def take_over(self, h: Handover) -> None:
        self.law.x = h.model_x_ug_per_ml.copy()
        self.e0 = None if h.e0_bis is None else h.e0_bis.copy()
        self.last_rate = h.last_rate_mg_per_s.copy()


_REGISTRY: dict[str, Callable[..., Controller]] = {}
_PARAMETERS: dict[str, tuple[str, ...] | None] = {}  # keyword arguments per algorithm (None: takes any)

C = TypeVar("C")


def register(name: str) -> Callable[[C], C]:
    """Class decorator: make the controller class available under `name` (`create`, `--algorithm`)."""
    def deco(cls: C) -> C:
        cls.name = name  # type: ignore[attr-defined]
        sig = inspect.signature(cls.__init__)  # type: ignore[misc]
        ps = list(sig.parameters.values())[2:]  # after self and setup
        any_kw = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in ps)
        _PARAMETERS[name] = None if any_kw else tuple(p.name for p in ps)
        _REGISTRY[name] = cls  # type: ignore[assignment]
        return cls
    return deco


def available() -> list[str]:
    return sorted(_REGISTRY)


def create(name: str, setup: ControllerSetup, **params: Any) -> Controller:
    """Build the controller registered under `name` (model-based, pid, tci, or a plug-in's)."""
    try:
        cls = _REGISTRY[name]
    except KeyError:
        raise UnknownController(name) from None
    accepted = _PARAMETERS[name]
    if accepted is not None and (unknown := sorted(set(params) - set(accepted))):
        raise UnknownParameter(name, unknown, list(accepted))
    return cls(setup, **params)


def switch_algorithm(old: Controller | None, name: str, setup: ControllerSetup) -> Controller:
    """A controller of algorithm `name` with default parameters, handed the old one's model, baseline and
    last rate (bumpless), and its BIS target when both algorithms have one."""
    new = create(name, setup)
    if old is not None:
        new.take_over(old.handover())
        if old.target_bis is not None and new.target_bis is not None and new.target_bis != old.target_bis:
            new.set_target_bis(old.target_bis)
    return new


def load_plugin(plugin: str) -> None:
    """Import a controller plug-in (it registers itself): an importable module path (`pkg.module`) or a
    Python file (`path/to/file.py`)."""
    try:
        if plugin.endswith(".py"):
            path = Path(plugin).resolve()
            name = f"mcps_plugin_{path.stem}"
            spec = importlib.util.spec_from_file_location(name, path)
            if spec is None or spec.loader is None:
                raise PluginError(plugin, "not a Python file")
            module = importlib.util.module_from_spec(spec)
            sys.modules[name] = module
            spec.loader.exec_module(module)
        else:
            importlib.import_module(plugin)
    except (ImportError, OSError) as e:
        raise PluginError(plugin, str(e)) from None
