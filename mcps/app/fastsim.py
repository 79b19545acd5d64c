"""A fused compiled case loop for the seed law: `mcps.app.sim.run_case` of the model-based controller
(`controller.model_based`) in one compiled call.

`run_case` steps the patients, monitors, pumps and the controller as separate cores, a few numpy calls
per core and sample; that is right for a case the devices also run over Zenoh, and costs about 1 us per
patient-step in dispatch alone. Here the whole sample (the patient's BIS: Hill, or Eleveld's slope split at
Ce50; the monitor's stimulation, band-limited noise and 0-100 clamp; the controller's internal Schnider
model, F1, the induction schedule of F2, the inverse Hill, the innovation, the corrected and capped target
Ce, effect-site targeting; the pump's delivery from its syringe; the patient's exact ZOH step) is one loop
over samples for a block of BLOCK_PATIENTS patients, whose tables and state stay in the processor's cache
for the whole case and whose series go to a contiguous panel; blocks run on numba's threads.

The numbers are `run_case`'s, bit for bit (tests/test_fastsim.py runs both on the same cases): every
operation is the one the cores do, in their order, under the project's strict IEEE rules
(`mcps.core.jit`); the noise comes from the same generator streams (`devices.monitor.model.noise_rng`,
drawn in the same blocks as `BandLimitedNoise`) and runs the same recursion. Only the seed law and
what the in-process runner does are fused: every BIS valid, no bolus, no occlusion, no operator.
`run_case_fast` returns the whole CaseResult; `iter_case_fast` hands the same case out eight patients at a
time from one reused buffer (memory bounded, and no first touch of gigabytes of fresh pages).
"""
from __future__ import annotations

import gc
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from controller.base import AVERAGE_PD, ControllerSetup, create
from controller.model_based import ModelBasedController
from controller.targeting import EffectSiteTargeting
from devices.monitor.model import BandLimitedNoise, disturbance_by_name, noise_rng
from devices.patient.model import PatientBatch, PatientTraits, patient_by_id
from mcps.app.sim import CaseConfig, CaseResult, SimError
from mcps.core.jit import kernel, parallel_kernel, prange
from mcps.core.pkpd import inverse_hill_1

__all__ = ["BLOCK_PATIENTS", "NOISE_CHUNK", "SEED_LAW", "FastCase", "FastSimUnsupported", "iter_case_fast",
           "run_case_fast", "supports"]

SEED_LAW = "model-based"  # the one controller this loop fuses
NOISE_CHUNK = 64  # patients whose noise is drawn at a time, a multiple of BLOCK_PATIENTS (a reused buffer)
BLOCK_PATIENTS = 8  # patients stepped side by side (`_largest_rates` has eight lanes; 64 bytes of each output row)


class FastSimUnsupported(SimError):
    """A case the fused loop does not run (another controller); `mcps.app.sim.run_case` runs it."""

    def __init__(self, what: str) -> None:
        super().__init__(f"the fused case loop runs only the {SEED_LAW} controller: {what}")


def supports(config: CaseConfig) -> bool:
    """Whether the fused loop runs this case (the seed law); every other case is `run_case`'s."""
    return config.controller == SEED_LAW


def run_case_fast(config: CaseConfig, patients: PatientBatch | None = None) -> CaseResult:
    """`mcps.app.sim.run_case(config, patients)` of the seed law, in one compiled loop: the same CaseResult,
    bit for bit (its arrays are views of one buffer, whose rows are padded to a whole block when the number of
    patients is not a multiple of BLOCK_PATIENTS). `patients` overrides the Table 1 ids (e.g. a drawn
    population); it is left in its final state, as `run_case` leaves it. Parameters are checked as the
    controller checks them."""
    case = FastCase.build(config, patients)
    n = case.batch.n
    blocks = -(-n // BLOCK_PATIENTS)
    out = np.empty((9, case.steps, blocks * BLOCK_PATIENTS))
    case.run(0, n, out.reshape(9, case.steps, blocks, BLOCK_PATIENTS), 0)
    return case.result(0, n, out[:, :, :n])


def iter_case_fast(config: CaseConfig, patients: PatientBatch | None = None) -> Iterator[CaseResult]:
    """The case of `run_case_fast`, BLOCK_PATIENTS patients at a time: each CaseResult holds the next
    patients' series (its `patients` says whose; every array (steps, <= BLOCK_PATIENTS) contiguous), bit for
    bit the columns `run_case` computes for them. The results share one buffer, so a result's arrays are
    overwritten by later ones: copy what you keep. Memory stays at NOISE_CHUNK patients' series however many
    patients there are (1000 patients x 2 h of every series is 0.5 GB, and first-touching that much memory
    costs this machine more than the stepping); each block writes its own contiguous panel of it."""
    case = FastCase.build(config, patients)
    n = case.batch.n
    panels = np.empty((NOISE_CHUNK // BLOCK_PATIENTS, 9, case.steps, BLOCK_PATIENTS))
    for lo in range(0, n, NOISE_CHUNK):
        hi = min(n, lo + NOISE_CHUNK)
        case.run(lo, hi, panels.transpose(1, 2, 0, 3), 0)
        for q, a in enumerate(range(lo, hi, BLOCK_PATIENTS)):
            b = min(hi, a + BLOCK_PATIENTS)
            yield case.result(a, b, panels[q, :, :, :b - a])


@dataclass(frozen=True)
class FastCase:
    """A seed-law case prepared for the fused loop: the patients, the controller's tables and coefficients,
    the stimulation at every sample. `run(lo, hi, out, q0)` steps patients lo..hi-1 through the whole case."""

    config: CaseConfig
    batch: PatientBatch
    t_s: np.ndarray
    loop_args: tuple[Any, ...]  # `_case_loop`'s arguments after the patient range and the noise draws
    noise_block: int  # BandLimitedNoise's draws per call of its generator
    _scratch: dict[str, np.ndarray] = field(default_factory=dict, repr=False, compare=False)  # the draws' buffer

    @property
    def steps(self) -> int:
        return int(self.t_s.size)

    @classmethod
    def build(cls, config: CaseConfig, patients: PatientBatch | None = None) -> FastCase:
        if not supports(config):
            raise FastSimUnsupported(f"got {config.controller!r}")
        batch = patients or PatientBatch(tuple(patient_by_id(i) for i in config.patient_ids), config.dt_s)
        if abs(batch.dt_s - config.dt_s) > 0:
            raise SimError(f"patient batch dt {batch.dt_s} s differs from the case's {config.dt_s} s")
        dt = config.dt_s
        steps = int(round(config.duration_s / dt))
        if steps < 1:
            raise SimError(f"duration {config.duration_s!r} s is shorter than one sample of {dt} s")
        drug = config.drug()
        # the controller of one patient: parameters checked as `create` checks them, filter coefficients as
        # the N-patient controller builds them (every channel alike)
        one = create(SEED_LAW, ControllerSetup(batch.traits[:1], dt, drug.max_rate_mg_per_s),
                     **config.controller_params)
        assert isinstance(one, ModelBasedController)
        law, idx = _targeting(batch.traits, dt, drug.max_rate_mg_per_s, one.law)
        f2_maintenance = tuple(map(float, one._f2_maintenance)) if one._f2_maintenance is not None else (0.0,) * 5
        t = np.arange(steps) * dt
        dist = disturbance_by_name(config.disturbance).array(t)
        noise_a, noise_g, noise_block = 0.0, 0.0, 0
        if config.noise_seed is not None:  # the recursion's a and g as BandLimitedNoise builds them (checks too)
            probe = BandLimitedNoise(np.random.default_rng(0), dt, config.noise_std_bis)
            noise_a, noise_g, noise_block = probe._a, probe._g, probe.block
        batch.x = np.array(batch.x, dtype=float)  # stepped in place, as run_case leaves it at the end
        # Hill's slope, or Eleveld's split at Ce50 (its upper slope; with the same slope above and below it is Hill)
        gamma_high = batch.gamma if batch.gamma_high is None else np.array(batch.gamma_high, dtype=float)
        args = (batch.pk._c, batch.x, batch.ce50, batch.gamma, gamma_high, batch.e0, batch.emax,
                noise_a, noise_g, config.noise_std_bis, dist, law._c, law._s, law._w, idx, drug.max_rate_mg_per_s,
                one.f1.passthrough, *_coefficients(one.f1), one.f2.passthrough, *_coefficients(one.f2),
                *f2_maintenance, bool(one.inducing[0]), one.target_bis, one.target_bis + one.induction_band,
                AVERAGE_PD["ce50_ug_per_ml"], AVERAGE_PD["gamma"], AVERAGE_PD["emax_bis"], one.ce_max,
                drug.concentration_mg_per_ml, float(config.syringe_ml), dt)
        return cls(config, batch, t, args, noise_block)

    def run(self, lo: int, hi: int, out: np.ndarray, q0: int) -> None:
        """Step patients lo..hi-1 (lo a multiple of BLOCK_PATIENTS) through the case; out (9, steps, blocks,
        BLOCK_PATIENTS) receives their series from block q0 on (see `_case_loop`), and the batch's state rows
        lo..hi-1 end at the final state. The noise is drawn NOISE_CHUNK patients at a time into one buffer
        (fresh memory costs more than drawing it)."""
        with _no_gc():
            for a in range(lo, hi, NOISE_CHUNK):
                b = min(hi, a + NOISE_CHUNK)
                draws = self._scratch["draws"] = self._draws(a, b, self._scratch.get("draws"))
                _case_loop(a, b, draws[:b - a], *self.loop_args, out, q0 + (a - lo) // BLOCK_PATIENTS)

    def result(self, lo: int, hi: int, out: np.ndarray) -> CaseResult:
        """The CaseResult of patients lo..hi-1 from `run`'s out (the arrays are views of it)."""
        bis_true, bis_meas, bis_obs, rate, cp, ce, tce, mce, inn = out
        return CaseResult(self.config, self.batch.traits[lo:hi], self.t_s, bis_true, bis_meas, bis_obs, rate,
                          cp, ce, tce, mce, inn)

    def _draws(self, lo: int, hi: int, buf: np.ndarray | None = None) -> np.ndarray:
        """The standard normal draws of patients lo..hi-1's monitor noise (hi - lo, draws), in the blocks
        `BandLimitedNoise` draws them, from the stream `run_case` gives each patient (its Table 1 id, else
        its index): the first starts the stationary state, then one per sample. No noise: no draws. Into `buf`
        (its first hi - lo rows) when it is big enough."""
        cfg = self.config
        if cfg.noise_seed is None:
            return np.zeros((hi - lo, 0))
        block = self.noise_block
        per = -(-(self.steps + 1) // block) * block
        draws = buf if buf is not None and buf.shape[0] >= hi - lo and buf.shape[1] == per else np.empty((hi - lo, per))
        for i in range(lo, hi):
            tr = self.batch.traits[i]
            rng = noise_rng(cfg.noise_seed, int(tr.id) if tr.id.isdigit() else i)
            for b in range(0, per, block):
                rng.standard_normal(block, out=draws[i - lo, b:b + block])
        return draws


@contextmanager
def _no_gc() -> Iterator[None]:
    """The cyclic garbage collector off while the case runs: the noise generators it builds are freed by their
    reference counts, and a full collection over everything numba and scipy have loaded costs more than the
    drawing (about a quarter of a 1000-patient case's CPU here)."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def _coefficients(f: Any) -> tuple[float, float, float, float, float]:
    """(a11, a21, a22, b1, b2) of a filter whose channels share one time constant (zeros for a pass-through)."""
    if f.passthrough:
        return (0.0,) * 5
    return float(f.a11[0]), float(f.a21[0]), float(f.a22[0]), float(f.b1[0]), float(f.b2[0])


def _targeting(traits: tuple[PatientTraits, ...], dt_s: float, max_rate_mg_per_s: float,
               like: EffectSiteTargeting) -> tuple[EffectSiteTargeting, np.ndarray]:
    """The controller's internal model and targeting tables, built once per distinct set of demographics
    (a population drawn around one patient shares one) with the same horizon, grid and window as `like`;
    and each patient's row in them. The tables depend only on the Schnider PK of age, height, weight, sex."""
    rows: dict[tuple[float, float, float, str], int] = {}
    idx = np.empty(len(traits), dtype=np.int64)
    distinct: list[PatientTraits] = []
    for i, tr in enumerate(traits):
        key = (tr.age_yr, tr.height_cm, tr.weight_kg, tr.sex)
        if key not in rows:
            rows[key] = len(distinct)
            distinct.append(tr)
        idx[i] = rows[key]
    law = EffectSiteTargeting(tuple(distinct), dt_s, max_rate_mg_per_s, horizon_s=like.horizon_s,
                              grid_s=like.grid_s, window_s=like.window_s)
    return law, idx


@parallel_kernel
def _case_loop(lo, hi, draws, c, x, ce50, gamma, gamma_high, e0, emax, noise_a, noise_g, noise_std, dist,
               lc, ls, lw, idx, max_rate, f1_pass, f1a11, f1a21, f1a22, f1b1, f1b2,
               f2_pass, f2a11, f2a21, f2a22, f2b1, f2b2, m11, m21, m22, mb1, mb2,
               inducing0, target_bis, induction_end_bis, pd_ce50, pd_gamma, pd_emax, ce_max,
               conc, syringe_ml, dt, out, q0):
    """Every sample k of every patient, as run_case does it: true BIS of state k (Hill, or Eleveld's split slope) -> measured BIS
    (+ stimulation(t_k) + noise_k, clamped) -> the model-based controller's step (internal model advanced
    with the delivered infusion; first sample: E0 = measured BIS, F1 started there, target Ce from the
    inverse Hill of the target BIS; F1; end of induction switches F2 to its maintenance coefficients;
    inverse Hill of F1's output minus model Ce -> F2 -> innovation; target = clip(target Ce - innovation,
    0, ce_max); the largest rate keeping the predicted Ce at or below it) -> pump (mL/h, delivered from the
    syringe) -> the patient's ZOH step. Patients lo..hi-1 (their noise draws: draws' rows) in blocks of
    BLOCK_PATIENTS, each block through the whole case. out (9, steps, blocks, BLOCK_PATIENTS), any strides:
    out[0..8, k, q0 + q, b] = true, measured, noise-free observed BIS, delivered mg/s, Cp, Ce, target Ce,
    model Ce, innovation of patient lo + q BLOCK_PATIENTS + b at sample k. x's rows lo..hi-1 are left at the
    final state."""
    for q in prange(-(-(hi - lo) // BLOCK_PATIENTS)):  # blocks are independent: any thread, the same numbers
        i0 = lo + q * BLOCK_PATIENTS
        _block(i0, min(BLOCK_PATIENTS, hi - i0), lo, draws, c, x, ce50, gamma, gamma_high, e0, emax, noise_a,
               noise_g, noise_std, dist, lc, ls, lw, idx, max_rate, f1_pass, f1a11, f1a21, f1a22, f1b1, f1b2,
               f2_pass, f2a11, f2a21, f2a22, f2b1, f2b2, m11, m21, m22, mb1, mb2,
               inducing0, target_bis, induction_end_bis, pd_ce50, pd_gamma, pd_emax, ce_max,
               conc, syringe_ml, dt, out, q0 + q)


@kernel
def _block(i0, bn, lo, draws, c, x, ce50, gamma, gamma_high, e0, emax, noise_a, noise_g, noise_std, dist,
           lc, ls, lw, idx, max_rate, f1_pass, f1a11, f1a21, f1a22, f1b1, f1b2,
           f2_pass, f2a11, f2a21, f2a22, f2b1, f2b2, m11, m21, m22, mb1, mb2,
           inducing0, target_bis, induction_end_bis, pd_ce50, pd_gamma, pd_emax, ce_max,
           conc, syringe_ml, dt, out, oq):
    """`_case_loop` for the bn (<= BLOCK_PATIENTS) patients from i0, into out[:, :, oq]: one sample after
    another through the whole case, the block's state and tables in scratch arrays of its own."""
    steps = dist.shape[0]
    h = lw.shape[1]
    block = BLOCK_PATIENTS
    noisy = draws.shape[1] > 0
    sb = np.empty((5, h, block))  # the block's targeting tables: s0..s3 (free response per ug/mL), w
    xs = np.empty((block, 4))   # patient state
    mx = np.empty((block, 4))   # the controller's internal model
    f1x1 = np.empty(block)
    f1x2 = np.empty(block)
    f2x1 = np.empty(block)
    f2x2 = np.empty(block)
    fa = np.empty((5, block))   # F2's coefficients per patient (scheduled)
    inducing = np.empty(block, dtype=np.bool_)
    e0c = np.empty(block)       # the controller's E0
    ce_target = np.empty(block)
    nz = np.empty(block)        # noise state
    delivered = np.empty(block)
    remaining = np.empty(block)
    target = np.zeros(block)
    best = np.empty(block)
    for b in range(bn):
        i = i0 + b
        u = idx[i]
        for j in range(h):
            sb[4, j, b] = lw[u, j]
            for r in range(4):
                sb[r, j, b] = ls[r, u, j]
        for r in range(4):
            xs[b, r] = x[i, r]
            mx[b, r] = 0.0
        f1x1[b] = 0.0
        f1x2[b] = 0.0
        f2x1[b] = 0.0
        f2x2[b] = 0.0
        fa[0, b], fa[1, b], fa[2, b], fa[3, b], fa[4, b] = f2a11, f2a21, f2a22, f2b1, f2b2
        inducing[b] = inducing0
        nz[b] = draws[i - lo, 0] * noise_std if noisy else 0.0
        delivered[b] = 0.0
        remaining[b] = syringe_ml
    for b in range(bn, block):  # lanes past the last patient: inert
        sb[:, :, b] = 0.0
        mx[b, :] = 0.0
    for k in range(steps):
        d = dist[k]
        for b in range(bn):
            i = i0 + b
            # patient: true BIS of state k (seed Eq. 4; Eleveld's slope split at Ce50), clamped
            cei = xs[b, 3]
            cc = np.maximum(cei, 0.0)
            rr = (cc / ce50[i]) ** (gamma[i] if cc <= ce50[i] else gamma_high[i])
            bt = np.minimum(np.maximum(e0[i] - emax[i] * rr / (1.0 + rr), 0.0), 100.0)
            # monitor: stimulation + noise, clamped; the noise-free reading beside it
            y = np.minimum(np.maximum(bt + d + nz[b], 0.0), 100.0)
            obs = np.minimum(np.maximum(bt + d + 0.0, 0.0), 100.0)
            # controller: the internal model advanced with what the pump delivered
            m0, m1, m2, m3, ui = mx[b, 0], mx[b, 1], mx[b, 2], mx[b, 3], delivered[b]
            u = idx[i]
            for r in range(4):
                mx[b, r] = lc[0, r, u] * m0 + lc[1, r, u] * m1 + lc[2, r, u] * m2 + lc[3, r, u] * m3 \
                    + lc[4, r, u] * ui
            if k == 0:
                e0c[b] = y
                f1x1[b] = y
                f1x2[b] = y
                ce_target[b] = inverse_hill_1(target_bis, pd_ce50, pd_gamma, y, pd_emax, ce_max)
            if f1_pass:
                yf = y
            else:
                yf = f1x2[b]
                n1 = f1a11 * f1x1[b] + f1b1 * y
                n2 = f1a21 * f1x1[b] + f1a22 * f1x2[b] + f1b2 * y
                f1x1[b] = n1
                f1x2[b] = n2
            if inducing[b] and yf <= induction_end_bis:
                inducing[b] = False
                fa[0, b], fa[1, b], fa[2, b], fa[3, b], fa[4, b] = m11, m21, m22, mb1, mb2
            raw = inverse_hill_1(yf, pd_ce50, pd_gamma, e0c[b], pd_emax, ce_max) - mx[b, 3]
            if f2_pass:
                inn = raw
            else:
                inn = f2x2[b]
                n1 = fa[0, b] * f2x1[b] + fa[3, b] * raw
                n2 = fa[1, b] * f2x1[b] + fa[2, b] * f2x2[b] + fa[4, b] * raw
                f2x1[b] = n1
                f2x2[b] = n2
            target[b] = np.minimum(np.maximum(ce_target[b] - inn, 0.0), ce_max)
            out[0, k, oq, b] = bt
            out[1, k, oq, b] = y
            out[2, k, oq, b] = obs
            out[4, k, oq, b] = xs[b, 0]
            out[5, k, oq, b] = cei
            out[6, k, oq, b] = target[b]
            out[7, k, oq, b] = mx[b, 3]
            out[8, k, oq, b] = inn
        # effect-site targeting (controller.targeting._largest_rate), the block's eight patients side by side
        _largest_rates(sb, mx, target, best)
        for b in range(bn):
            i = i0 + b
            rate = np.minimum(np.maximum(best[b], 0.0), max_rate)
            # pump: mg/s -> mL/h, delivered over dt from what the syringe holds
            got = np.minimum(rate * 3600.0 / conc * dt / 3600.0, remaining[b])
            remaining[b] = remaining[b] - got
            dl = got * conc / dt
            delivered[b] = dl
            out[3, k, oq, b] = dl
            # patient: exact ZOH step with the delivered infusion
            x0, x1, x2, x3 = xs[b, 0], xs[b, 1], xs[b, 2], xs[b, 3]
            for r in range(4):
                xs[b, r] = c[0, r, i] * x0 + c[1, r, i] * x1 + c[2, r, i] * x2 + c[3, r, i] * x3 \
                    + c[4, r, i] * dl
            if noisy:
                nz[b] = noise_a * nz[b] + noise_g * draws[i - lo, k + 1]
    for b in range(bn):
        for r in range(4):
            x[i0 + b, r] = xs[b, r]


@kernel
def _lane(best, s, j, b, x0, x1, x2, x3, t):
    """One horizon point of `controller.targeting._largest_rate` for lane b: min(best, t w_j - free_j), with
    the free response summed as (((s0 x0 + s1 x1) + s2 x2) + s3 x3)."""
    return np.minimum(best, t * s[4, j, b] - (s[0, j, b] * x0 + s[1, j, b] * x1 + s[2, j, b] * x2 + s[3, j, b] * x3))


@kernel
def _largest_rates(s, mx, target, out):
    """min over the horizon j of (target / u_j - (G_j / u_j) x) for eight patients (s (5, h, 8): s0..s3, w).
    Each lane's minimum runs over j in order, as `_largest_rate` does; the eight lanes are separate scalars
    so that the compiler packs them into vector instructions (the loop's hot spot)."""
    a0 = a1 = a2 = a3 = a4 = a5 = a6 = a7 = np.inf
    for j in range(s.shape[1]):
        a0 = _lane(a0, s, j, 0, mx[0, 0], mx[0, 1], mx[0, 2], mx[0, 3], target[0])
        a1 = _lane(a1, s, j, 1, mx[1, 0], mx[1, 1], mx[1, 2], mx[1, 3], target[1])
        a2 = _lane(a2, s, j, 2, mx[2, 0], mx[2, 1], mx[2, 2], mx[2, 3], target[2])
        a3 = _lane(a3, s, j, 3, mx[3, 0], mx[3, 1], mx[3, 2], mx[3, 3], target[3])
        a4 = _lane(a4, s, j, 4, mx[4, 0], mx[4, 1], mx[4, 2], mx[4, 3], target[4])
        a5 = _lane(a5, s, j, 5, mx[5, 0], mx[5, 1], mx[5, 2], mx[5, 3], target[5])
        a6 = _lane(a6, s, j, 6, mx[6, 0], mx[6, 1], mx[6, 2], mx[6, 3], target[6])
        a7 = _lane(a7, s, j, 7, mx[7, 0], mx[7, 1], mx[7, 2], mx[7, 3], target[7])
    out[0], out[1], out[2], out[3], out[4], out[5], out[6], out[7] = a0, a1, a2, a3, a4, a5, a6, a7
