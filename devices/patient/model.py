"""Pure patient core: N virtual patients (Schnider PK + Hill PD, `mcps.core.pkpd`), Table 1, population
draws. No I/O.

Time is in seconds, infusion in mg/s, concentrations in ug/mL (= mg/L), volumes in L.
All arrays carry a leading patient axis of length N so one core steps many patients at once;
a device process uses N = 1.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from functools import lru_cache
from importlib import resources

import numpy as np

from mcps.core.pkpd import (  # noqa: F401
    DiscretePK,
    InvalidDemographics,
    PatientError,
    PatientTraits,
    PKParameters,
    hill_bis,
    inverse_hill,
    lean_body_mass_kg,
    schnider_parameters,
    state_space,
    zoh,
    zoh_apply,
)

DEFAULT_PATIENT_ID = 13  # the seed paper's Table 1 patient of every case unless told otherwise (Fig. 7-9)


@dataclass
class PatientBatch:
    """N virtual patients stepped together; the pure core of the patient device."""

    traits: tuple[PatientTraits, ...]
    dt_s: float
    pks: tuple[PKParameters, ...] | None = None  # None: Schnider from the demographics
    x: np.ndarray = field(init=False)  # (N, 4) ug/mL

    @classmethod
    def from_population(cls, patients: list[VariedPatient], dt_s: float) -> PatientBatch:
        return cls(tuple(p.traits for p in patients), dt_s, tuple(p.pk for p in patients))

    def __post_init__(self) -> None:
        self.traits = tuple(self.traits)
        if not self.traits:
            raise PatientError("no patients given")
        pks = self.pks if self.pks is not None else tuple(schnider_parameters(t) for t in self.traits)
        if len(pks) != len(self.traits):
            raise PatientError("one PK parameter set per patient is needed")
        self.pk = DiscretePK.build(list(pks), self.dt_s)
        self.ce50 = np.array([t.ce50_ug_per_ml for t in self.traits])
        self.gamma = np.array([t.gamma for t in self.traits])
        self.e0 = np.array([t.e0_bis for t in self.traits])
        self.emax = np.array([t.emax_bis for t in self.traits])
        self.x = np.zeros((len(self.traits), 4))

    @property
    def n(self) -> int:
        return len(self.traits)

    @property
    def cp_ug_per_ml(self) -> np.ndarray:
        return self.x[:, 0]

    @property
    def ce_ug_per_ml(self) -> np.ndarray:
        return self.x[:, 3]

    def bis(self) -> np.ndarray:
        """True (noise-free) BIS of each patient at the current state."""
        return hill_bis(self.x[:, 3], self.ce50, self.gamma, self.e0, self.emax)

    def step(self, rate_mg_per_s: np.ndarray) -> np.ndarray:
        """Advance by dt with the delivered infusion held over the step; returns the new state."""
        self.x = self.pk.step(self.x, np.asarray(rate_mg_per_s, dtype=float))
        return self.x


def load_table1() -> dict[int, PatientTraits]:
    """The 13 patients of the seed paper's Table 1, shipped as a data file."""
    data = json.loads(resources.files(__package__).joinpath("table1_patients.json").read_text())
    out = {}
    for p in data["patients"]:
        pid = p.pop("id")
        out[pid] = PatientTraits(id=str(pid), **p)
    return out


@lru_cache(maxsize=1)
def table1() -> dict[int, PatientTraits]:
    return load_table1()


def patient_by_id(pid: int) -> PatientTraits:
    try:
        return table1()[int(pid)]
    except (KeyError, ValueError):
        raise PatientError(f"unknown patient id {pid!r}: Table 1 has patients 1-13") from None


# Log-normal inter-individual variability, standard deviations of the log (omega), from
# Eleveld et al. 2018 (Br J Anaesth 120:942) for PK and Ce50; gamma and Emax as in Ionescu 2008's spread.
OMEGA = {
    "v1": 0.610 ** 0.5, "v2": 0.565 ** 0.5, "v3": 0.597 ** 0.5,
    "cl1": 0.265 ** 0.5, "cl2": 0.346 ** 0.5, "cl3": 0.209 ** 0.5,
    "ce50": 0.242 ** 0.5, "gamma": 0.3, "emax": 0.15,
}


@dataclass(frozen=True)
class VariedPatient:
    """A patient drawn from a population: nominal traits with PK and PD scaled log-normally."""

    traits: PatientTraits
    pk: PKParameters


def draw_population(nominal: PatientTraits, n: int, rng: np.random.Generator) -> list[VariedPatient]:
    """Draw n patients around a nominal one with log-normal PK/PD variability (see OMEGA)."""
    pk0 = schnider_parameters(nominal)
    out = []
    for i in range(n):
        eta = {k: rng.normal(0.0, w) for k, w in OMEGA.items()}
        pk = PKParameters(
            v1_l=pk0.v1_l * np.exp(eta["v1"]), v2_l=pk0.v2_l * np.exp(eta["v2"]), v3_l=pk0.v3_l * np.exp(eta["v3"]),
            cl1_l_per_min=pk0.cl1_l_per_min * np.exp(eta["cl1"]), cl2_l_per_min=pk0.cl2_l_per_min * np.exp(eta["cl2"]),
            cl3_l_per_min=pk0.cl3_l_per_min * np.exp(eta["cl3"]), ke0_per_min=pk0.ke0_per_min,
        )
        tr = replace(nominal, id=f"{nominal.id}-pop{i}",
                     ce50_ug_per_ml=nominal.ce50_ug_per_ml * float(np.exp(eta["ce50"])),
                     gamma=nominal.gamma * float(np.exp(eta["gamma"])),
                     emax_bis=nominal.emax_bis * float(np.exp(eta["emax"])))
        out.append(VariedPatient(tr, pk))
    return out
