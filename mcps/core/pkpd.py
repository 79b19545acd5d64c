"""Propofol PK/PD maths shared by the patient and the controller's internal model: Schnider PK,
exact zero-order-hold discretisation, the Hill curve and its inverse. No I/O.

Time is in seconds, infusion in mg/s, concentrations in ug/mL (= mg/L), volumes in L.
All arrays carry a leading patient axis of length N so one core steps many patients at once;
a device process uses N = 1.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import Literal, Protocol

import numpy as np
from scipy.linalg import expm

from mcps.core.errors import McpsError
from mcps.core.jit import kernel, ufunc

Sex = Literal["F", "M"]


class PatientError(McpsError, ValueError):
    """A patient description that cannot be simulated."""


class InvalidDemographics(PatientError):
    def __init__(self, what: str, value: object) -> None:
        super().__init__(f"invalid patient demographics: {what} = {value!r}")


@dataclass(frozen=True)
class PatientTraits:
    """Demographics and Hill PD parameters of one patient (seed paper, Table 1)."""

    age_yr: float
    height_cm: float
    weight_kg: float
    sex: Sex
    ce50_ug_per_ml: float
    gamma: float
    e0_bis: float
    emax_bis: float
    id: str = "custom"

    def __post_init__(self) -> None:
        if self.sex not in ("F", "M"):
            raise InvalidDemographics("sex (expected 'F' or 'M')", self.sex)
        for name in ("age_yr", "height_cm", "weight_kg", "ce50_ug_per_ml", "gamma", "emax_bis"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise InvalidDemographics(name + " (must be a positive finite number)", v)
        if not (0 < self.e0_bis <= 100):
            raise InvalidDemographics("e0_bis (must be in (0, 100])", self.e0_bis)
        if lean_body_mass_kg(self.weight_kg, self.height_cm, self.sex) <= 0:
            raise InvalidDemographics(
                "lean body mass (James formula is negative for this weight and height)",
                (self.weight_kg, self.height_cm),
            )
        pk = schnider_parameters(self)
        for name in ("v2_l", "cl1_l_per_min", "cl2_l_per_min"):
            if getattr(pk, name) <= 0:
                raise InvalidDemographics(f"Schnider {name} (non-positive for these demographics)", getattr(pk, name))


def lean_body_mass_kg(weight_kg: float, height_cm: float, sex: str) -> float:
    """James lean body mass (seed paper Eq. 3; James 1976), height in cm."""
    if sex == "M":
        return 1.1 * weight_kg - 128.0 * (weight_kg / height_cm) ** 2
    return 1.07 * weight_kg - 148.0 * (weight_kg / height_cm) ** 2


class Demographics(Protocol):
    """What the Schnider PK model needs of a patient (PatientTraits, or any record with these fields)."""

    @property
    def age_yr(self) -> float: ...
    @property
    def height_cm(self) -> float: ...
    @property
    def weight_kg(self) -> float: ...
    @property
    def sex(self) -> str: ...


@dataclass(frozen=True)
class PKParameters:
    """Three-compartment propofol PK with an effect site; volumes in L, clearances in L/min."""

    v1_l: float
    v2_l: float
    v3_l: float
    cl1_l_per_min: float
    cl2_l_per_min: float
    cl3_l_per_min: float
    ke0_per_min: float


def schnider_parameters(t: Demographics) -> PKParameters:
    """Schnider et al. 1998 (Anesthesiology 88:1170) / 1999 (90:1502) propofol PK.

    V3 = 238 L and the 0.0456 / 0.0264 Cl1 coefficients are the published values; the seed paper
    prints 2.38, 0.456 and 0.264 (see ERRATA).
    """
    lbm = lean_body_mass_kg(t.weight_kg, t.height_cm, t.sex)
    return PKParameters(
        v1_l=4.27,
        v2_l=18.9 - 0.391 * (t.age_yr - 53.0),
        v3_l=238.0,
        cl1_l_per_min=1.89 + 0.0456 * (t.weight_kg - 77.0) - 0.0681 * (lbm - 59.0) + 0.0264 * (t.height_cm - 177.0),
        cl2_l_per_min=1.29 - 0.024 * (t.age_yr - 53.0),
        cl3_l_per_min=0.836,
        ke0_per_min=0.456,
    )


def state_space(pk: PKParameters) -> tuple[np.ndarray, np.ndarray]:
    """Continuous (A, B) of seed Eq. 1 in seconds: x = [c1, c2, c3, ce] ug/mL, u in mg/s."""
    k10 = pk.cl1_l_per_min / pk.v1_l
    k12 = pk.cl2_l_per_min / pk.v1_l
    k13 = pk.cl3_l_per_min / pk.v1_l
    k21 = pk.cl2_l_per_min / pk.v2_l
    k31 = pk.cl3_l_per_min / pk.v3_l
    ke0 = pk.ke0_per_min  # k1e = ke0 (seed Eq. 1, Schnider 1999)
    # Concentration form of the mammillary model (dC2/dt = k21 (C1 - C2), ...). Seed Eq. 1 writes
    # the amount form (k21 c2 into c1) over concentrations; that is only right if V1 = V2 = V3.
    a_per_min = np.array(
        [
            [-(k10 + k12 + k13), k12, k13, 0.0],
            [k21, -k21, 0.0, 0.0],
            [k31, 0.0, -k31, 0.0],
            [ke0, 0.0, 0.0, -ke0],
        ]
    )
    b = np.array([1.0 / pk.v1_l, 0.0, 0.0, 0.0])  # mg/s into V1 L gives ug/mL per s
    return a_per_min / 60.0, b


def zoh(a: np.ndarray, b: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation via the matrix exponential of [[A, B], [0, 0]].

    Cached by value: the patient and the controller's internal model of it share one computation."""
    ad, bd = _zoh_cached(a.tobytes(), b.tobytes(), a.shape[0], float(dt_s))
    return ad.copy(), bd.copy()


@lru_cache(maxsize=4096)
def _zoh_cached(a_bytes: bytes, b_bytes: bytes, n: int, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    a = np.frombuffer(a_bytes).reshape(n, n)
    b = np.frombuffer(b_bytes)
    return _zoh(a, b, dt_s)


def _zoh(a: np.ndarray, b: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    n = a.shape[0]
    m = np.zeros((n + 1, n + 1))
    m[:n, :n] = a
    m[:n, n] = b
    e = expm(m * dt_s)
    return e[:n, :n], e[:n, n]


@dataclass(frozen=True)
class DiscretePK:
    """ZOH-discretised PK of N patients for one sample time: x[k+1] = Ad x[k] + Bd u[k]."""

    dt_s: float
    ad: np.ndarray  # (N, 4, 4)
    bd: np.ndarray  # (N, 4)
    _c: np.ndarray = field(init=False, repr=False, compare=False)  # zoh_stack(ad, bd), built once

    @classmethod
    def build(cls, pks: list[PKParameters], dt_s: float) -> DiscretePK:
        if not (dt_s > 0 and np.isfinite(dt_s)):
            raise PatientError(f"sample time must be positive, got {dt_s!r}")
        mats = [zoh(*state_space(pk), dt_s) for pk in pks]
        return cls(dt_s, np.stack([m[0] for m in mats]), np.stack([m[1] for m in mats]))

    def __post_init__(self) -> None:
        object.__setattr__(self, "_c", zoh_stack(self.ad, self.bd))

    def step(self, x: np.ndarray, rate_mg_per_s: np.ndarray) -> np.ndarray:
        """One exact step with the infusion held constant over dt; x (N, 4), rate (N,)."""
        return zoh_apply(self._c, x, rate_mg_per_s)


def zoh_stack(ad: np.ndarray, bd: np.ndarray) -> np.ndarray:
    """(5, 4, N) contiguous: the columns Ad[:, :, j] of N matrices, each transposed, then Bd transposed."""
    return np.ascontiguousarray(np.concatenate([ad.transpose(2, 1, 0), bd.T[None]]))


@kernel
def zoh_apply(c: np.ndarray, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """x' = Ad x + Bd u for N systems: per row (((Ad_0 x_0 + Ad_1 x_1) + Ad_2 x_2) + Ad_3 x_3) + Bd u.

    `c` from `zoh_stack`; x (N, 4), u (N,), result (N, 4). One compiled loop per patient (see
    `mcps.core.jit`): a patient's numbers do not depend on the batch size N, which a batched matrix
    product handed to BLAS (whose summation order may depend on memory layout) would not promise.
    """
    n = x.shape[0]
    out = np.empty((n, 4))
    for i in range(n):
        x0, x1, x2, x3, ui = x[i, 0], x[i, 1], x[i, 2], x[i, 3], u[i]
        for r in range(4):
            out[i, r] = c[0, r, i] * x0 + c[1, r, i] * x1 + c[2, r, i] * x2 + c[3, r, i] * x3 + c[4, r, i] * ui
    return out


@ufunc("float64(float64, float64, float64, float64, float64)")
def hill_bis(ce_ug_per_ml, ce50, gamma, e0, emax):
    """Hill curve (seed Eq. 4), BIS clamped to the monitor's 0-100 range (ERRATA: Emax > E0). A ufunc:
    any shapes broadcast, as hill_bis(ce, ce50, gamma, e0, emax)."""
    r = (np.maximum(ce_ug_per_ml, 0.0) / ce50) ** gamma
    return np.minimum(np.maximum(e0 - emax * r / (1.0 + r), 0.0), 100.0)


@kernel
def inverse_hill_1(bis, ce50, gamma, e0, emax, ce_max):
    """Inverse Hill (seed Eq. 5) of one BIS value; `inverse_hill` applies it element-wise."""
    num = e0 - bis
    den = emax - e0 + bis
    if num > 0.0 and den > 0.0:
        return np.minimum(ce50 * (num / den) ** (1.0 / gamma), ce_max)
    if num > 0.0:  # at or below E0 - Emax: unreachable, the most the model allows
        return ce_max
    return np.minimum(0.0, ce_max)  # at or above E0 (or not a number): no drug


@ufunc("float64(float64, float64, float64, float64, float64, float64)")
def _inverse_hill(bis, ce50, gamma, e0, emax, ce_max):
    return inverse_hill_1(bis, ce50, gamma, e0, emax, ce_max)


def inverse_hill(bis: np.ndarray, ce50: np.ndarray, gamma: np.ndarray, e0: np.ndarray, emax: np.ndarray,
                 ce_max_ug_per_ml: float = 20.0) -> np.ndarray:
    """Inverse Hill (seed Eq. 5): the effect-site concentration that gives this BIS.

    BIS at or above E0 maps to 0; BIS at or below E0 - Emax (unreachable) maps to ce_max.
    Element-wise over broadcast arguments (a compiled ufunc).
    """
    return _inverse_hill(bis, ce50, gamma, e0, emax, ce_max_ug_per_ml)


# Infusion-rate units (mL/h of a mg/mL solution at the pump, mg/s in the models)
def ml_per_h_to_mg_per_s(rate_ml_per_h, concentration_mg_per_ml):
    """mL/h of a mg/mL solution to mg/s."""
    return rate_ml_per_h * concentration_mg_per_ml / 3600.0


def mg_per_s_to_ml_per_h(rate_mg_per_s, concentration_mg_per_ml):
    """mg/s to mL/h of a mg/mL solution."""
    return rate_mg_per_s * 3600.0 / concentration_mg_per_ml


# The drug library's default entry (propofol 10 mg/mL, at most 1200 mL/h): the pump's, the controller's and the
# in-process runner's defaults, stated once
DEFAULT_DRUG = "propofol"
DEFAULT_CONCENTRATION_MG_PER_ML = 10.0
DEFAULT_MAX_RATE_ML_PER_H = 1200.0
