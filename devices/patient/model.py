"""Pure patient core: N virtual patients, Table 1, population draws, and the truth models. No I/O.

A truth model is what the simulated patient really is, which the controller does not know (it builds
its own internal model from the patient's demographics: Schnider PK and average PD):
- "schnider" (the default, the seed paper's patient): Schnider 1998/1999 PK (`mcps.core.pkpd`) and the
  patient's own Hill PD (Table 1's values);
- "eleveld": Eleveld et al. 2018 PK and its BIS model with the Hill slope split at Ce50
  (`mcps.core.eleveld`), typical for the demographics or drawn from the paper's variability;
- "schnider-bouillon" (as python-anesthesia-simulator's random patient): Schnider PK with Schnider
  1998's inter-individual variability and Bouillon et al. 2004's BIS model of propofol alone
  (Anesthesiology 100:1353, doi:10.1097/00000542-200406000-00006), typical or drawn (`BOUILLON`).

Time is in seconds, infusion in mg/s, concentrations in ug/mL (= mg/L), volumes in L.
All arrays carry a leading patient axis of length N so one core steps many patients at once;
a device process uses N = 1.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from functools import lru_cache
from importlib import resources
from types import MappingProxyType
from typing import Final

import numpy as np

from mcps.core.eleveld import EleveldDemographics, draw_eleveld, eleveld_bis, eleveld_typical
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
    gamma_high: tuple[float, ...] | None = None  # Eleveld: Hill slope above Ce50 (None: one slope, traits.gamma)
    truths: tuple[str, ...] | None = None  # each patient's truth model (None: "schnider" for all)
    x: np.ndarray = field(init=False)  # (N, 4) ug/mL

    @classmethod
    def from_population(cls, patients: list[VariedPatient], dt_s: float) -> PatientBatch:
        split = any(p.gamma_high is not None for p in patients)
        return cls(tuple(p.traits for p in patients), dt_s, tuple(p.pk for p in patients),
                   tuple(p.traits.gamma if p.gamma_high is None else p.gamma_high for p in patients) if split else None,
                   tuple(p.truth for p in patients))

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
        if self.gamma_high is not None and len(self.gamma_high) != len(self.traits):
            raise PatientError("one upper Hill slope per patient is needed")
        self._gamma_high = None if self.gamma_high is None else np.array(self.gamma_high, dtype=float)
        if self.truths is None:
            self.truths = ("schnider",) * len(self.traits)
        if len(self.truths) != len(self.traits):
            raise PatientError("one truth model name per patient is needed")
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
        if self._gamma_high is not None:  # slope split at Ce50 (Eleveld); with gamma_high == gamma it is Hill's
            return eleveld_bis(self.x[:, 3], self.ce50, self.gamma, self._gamma_high, self.e0, self.emax)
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
    """A patient as the simulation's truth: traits (demographics and Hill PD), PK, the Hill slope above Ce50
    where the model splits it (Eleveld; None: one slope) and the truth model's name."""

    traits: PatientTraits
    pk: PKParameters
    gamma_high: float | None = None
    truth: str = "schnider"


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


TRUTH_MODELS: Final = ("schnider", "eleveld", "schnider-bouillon")
DEFAULT_TRUTH: Final = "schnider"

# Bouillon et al. 2004, BIS of propofol alone (no remifentanil): Ce50 4.47 ug/mL, gamma 1.43, E0 97.4,
# Emax = E0; inter-individual variability as coefficients of variation (Ce50 18.2 %, gamma 30.4 %),
# applied log-normally (omega^2 = ln(1 + CV^2)), the values and the convention of python-anesthesia-
# simulator 1.0.0 (pd_models.BIS_model).
BOUILLON: Final = MappingProxyType({"ce50_ug_per_ml": 4.47, "gamma": 1.43, "e0_bis": 97.4,
                                    "cv_ce50": 0.182, "cv_gamma": 0.304})

# Schnider et al. 1998 (Anesthesiology 88:1170) inter-individual variability of the PK, read as the variances
# of the log-normal etas (omega^2) of its Table 3. python-anesthesia-simulator 1.0.0 multiplies these numbers
# by the parameter's typical value and takes the product for a coefficient of variation (V3: 238 L x 0.1435,
# an omega of 2.7, i.e. V3 spread by a factor of 15 at one SD), which we take for a unit slip and do not
# follow. Schnider reports no variability for ke0; 42 % (CV) as that simulator assumes.
SCHNIDER_OMEGA_SQ: Final = MappingProxyType({"v1": 0.0404, "v2": 0.01, "v3": 0.1435, "cl1": 0.1005,
                                             "cl2": 0.01, "cl3": 0.1179, "ke0": float(np.log(1 + 0.42**2))})


class TruthError(PatientError):
    """A truth model that does not exist, or asked for in a way it cannot be."""

    def __init__(self, why: str) -> None:
        super().__init__(f"truth model: {why}")


def _rng(rng: np.random.Generator | int) -> np.random.Generator:
    return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)


def eleveld_truth(traits: PatientTraits, rng: np.random.Generator | int | None = None) -> VariedPatient:
    """The Eleveld 2018 patient of these demographics (with opioids, arterial): typical when `rng` is None,
    else drawn (`mcps.core.eleveld.draw_eleveld`). Its traits carry Eleveld's Ce50, lower slope and E0 = Emax."""
    demo = EleveldDemographics(age_yr=float(traits.age_yr), weight_kg=float(traits.weight_kg),
                               height_cm=float(traits.height_cm), sex=traits.sex)
    p = eleveld_typical(demo) if rng is None else draw_eleveld(demo, _rng(rng))
    tr = replace(traits, ce50_ug_per_ml=p.pd.ce50_ug_per_ml, gamma=p.pd.gamma, e0_bis=p.pd.e0_bis,
                 emax_bis=p.pd.emax_bis)
    return VariedPatient(tr, p.pk, gamma_high=p.pd.gamma2, truth="eleveld")


def schnider_bouillon_truth(traits: PatientTraits, rng: np.random.Generator | int | None = None) -> VariedPatient:
    """Schnider PK and Bouillon 2004 BIS of these demographics: typical when `rng` is None, else drawn
    (etas for v1, v2, v3, cl1, cl2, cl3, ke0, then Ce50 and gamma, in that order, from `rng`)."""
    pk = schnider_parameters(traits)
    ce50, gamma = BOUILLON["ce50_ug_per_ml"], BOUILLON["gamma"]
    if rng is not None:
        g = _rng(rng)
        w = np.sqrt(np.array(list(SCHNIDER_OMEGA_SQ.values())))
        e = np.exp(g.standard_normal(len(w)) * w)
        pk = PKParameters(v1_l=pk.v1_l * e[0], v2_l=pk.v2_l * e[1], v3_l=pk.v3_l * e[2],
                          cl1_l_per_min=pk.cl1_l_per_min * e[3], cl2_l_per_min=pk.cl2_l_per_min * e[4],
                          cl3_l_per_min=pk.cl3_l_per_min * e[5], ke0_per_min=pk.ke0_per_min * e[6])
        wpd = np.sqrt(np.log1p(np.array([BOUILLON["cv_ce50"], BOUILLON["cv_gamma"]]) ** 2))
        epd = np.exp(g.standard_normal(2) * wpd)
        ce50, gamma = ce50 * float(epd[0]), gamma * float(epd[1])
    tr = replace(traits, ce50_ug_per_ml=ce50, gamma=gamma, e0_bis=BOUILLON["e0_bis"], emax_bis=BOUILLON["e0_bis"])
    return VariedPatient(tr, pk, truth="schnider-bouillon")


def truth_patient(traits: PatientTraits, truth: str = DEFAULT_TRUTH,
                  rng: np.random.Generator | int | None = None) -> VariedPatient:
    """The patient of these traits under a truth model (`TRUTH_MODELS`); `rng` (a Generator or a seed)
    draws its variability, None keeps the model's typical values. "schnider" is the traits' own patient
    (Schnider PK, their Hill PD) and has no drawn variant here (see `draw_population`)."""
    if truth == "schnider":
        if rng is not None:
            raise TruthError("'schnider' is the patient's own Table 1 model and draws nothing; "
                             "choose 'eleveld' or 'schnider-bouillon' for drawn variability")
        return VariedPatient(traits, schnider_parameters(traits))
    if truth == "eleveld":
        return eleveld_truth(traits, rng)
    if truth == "schnider-bouillon":
        return schnider_bouillon_truth(traits, rng)
    raise TruthError(f"unknown model {truth!r}; choose one of {', '.join(TRUTH_MODELS)}")


def two_drug_truth(traits: PatientTraits, truth: str = DEFAULT_TRUTH,
                   rng: np.random.Generator | int | None = None) -> VariedPatient:
    """`truth_patient` for a patient under propofol and remifentanil (`mcps.core.twodrug.TwoDrugBatch`, which
    takes this patient's propofol PK and Hill PD into the Bouillon 2004 response surface). The surface has one
    Hill slope: the "eleveld" truth, whose slope splits at Ce50, is refused rather than run as another model."""
    if truth == "eleveld":
        raise TruthError("'eleveld' splits its Hill slope at Ce50 and has no two-drug response surface here; a "
                         "patient given remifentanil takes 'schnider' or 'schnider-bouillon'")
    return truth_patient(traits, truth, rng)
