"""The pump's drug library: one entry of hard limits per drug, chosen by name (`mcps pump --drug NAME`).

- propofol 10 mg/mL: `DrugLibraryEntry()` exactly as before (1200 mL/h, 30 mL bolus, 3000 mg/h).
- remifentanil 50 ug/mL (0.05 mg/mL):
  - rate at most 1200 mL/h = 16.7 ug/s, the remifentanil limit of Merigo et al. 2019's MISO PID as
    python-anesthesia-simulator's reproduction runs it (docs/source/examples/pid_sim_functions.py: 16.67 ug/s
    beside propofol's 6.67 mg/s), the same volume rate as propofol's limit and the MISO PID's default
    (`controller.miso_pid.DEFAULT_REMIFENTANIL_MAX_ML_PER_H`): an induction rate, bounded over time by
  - at most 12 mg in any hour: 2 ug/kg/min for a 100 kg patient, the top of the maintenance range
    (0.05-2 ug/kg/min) of the remifentanil label (Ultiva prescribing information);
  - a bolus of at most 2 mL = 100 ug: the label's largest single dose, 1 ug/kg, for a 100 kg patient.
  Doses are in mg on the pump interface like every drug's (remifentanil ug = 1000 x mg).
"""
from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

from devices.pump.model import DrugLibraryEntry
from mcps.core.errors import McpsError
from mcps.core.messages import PROPOFOL, REMIFENTANIL

REMIFENTANIL_CONCENTRATION_MG_PER_ML = 0.05  # 50 ug/mL

DRUG_LIBRARY: Mapping[str, DrugLibraryEntry] = MappingProxyType({
    PROPOFOL: DrugLibraryEntry(),
    REMIFENTANIL: DrugLibraryEntry(drug=REMIFENTANIL, concentration_mg_per_ml=REMIFENTANIL_CONCENTRATION_MG_PER_ML,
                                   max_rate_ml_per_h=1200.0, max_bolus_ml=2.0, max_dose_mg_per_h=12.0),
})
assert all(e.drug == name for name, e in DRUG_LIBRARY.items()), "each entry under its own drug's name"


class UnknownDrugError(McpsError, KeyError):
    """A drug name that is not in the library."""

    def __init__(self, name: str) -> None:
        self.name = name
        super().__init__(f"drug {name!r} is not in the pump's drug library (known: {', '.join(DRUG_LIBRARY)})")

    def __str__(self) -> str:  # KeyError's own would quote the message
        return str(self.args[0])


def drug_entry(name: str) -> DrugLibraryEntry:
    """The library entry of a drug by name; UnknownDrugError names the known drugs."""
    try:
        return DRUG_LIBRARY[name]
    except KeyError:
        raise UnknownDrugError(name) from None


def library_default(field: str) -> str:
    """What a limit defaults to, drug by drug (`mcps pump`'s help): "the drug's: propofol 10, remifentanil 0.05"."""
    return "the drug's: " + ", ".join(f"{name} {getattr(e, field):g}" for name, e in DRUG_LIBRARY.items())
