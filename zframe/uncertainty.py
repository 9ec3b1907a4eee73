"""How far a fitted pose can be trusted: the covariance of the 6 pose parameters and the
target registration error (TRE) it implies.

The multi-slice fit (:mod:`zframe.solving`) minimises the in-plane residuals of the
tube centres, each measured in its own slice plane against the point where the posed
model tube crosses that plane. Linearised at the solution, the residuals are
``r ~ r0 - J dx`` for a small pose change ``dx``; with independent centre errors of
covariance ``sigma^2 C_i`` the least-squares pose has covariance

``Sigma = sigma^2 (J^T W J)^-1``,  ``W = blockdiag(C_i^-1)``

(Gauss-Markov; the same first-order argument as Fitzpatrick, West & Maurer's TRE for
point registration, :func:`zframe.registration.predict_tre`, which this module
generalises from paired points to points constrained to lines). The relative
covariances ``C_i`` are the ones the solver whitened with (the detection's own
centroid covariances, else the section-shape model).

The error scales are **measured** from the fit's own residuals, never assumed, as
variance components (an unbiased moment estimator: ``E[r^T A r] = tr(A M E M)`` with
``M = I - H`` the residual maker, one equation per component):

- independent centre noise, **separately for parallel and diagonal tubes** (their
  centres are measured differently well: a diagonal's section is elongated and its
  centre moves with partial volume and blur in ways a round section's does not);
- an error **shared by all centres of one tube**, the same in every slice (intensity
  shading across a section shifts its centroid; a tube off its model position). Such
  an error does not average down over slices; treating it as independent noise
  would understate the pose error by up to the square root of the number of slices;
- an error of one tube's centres that **grows linearly along the slab** (``tube
  slope``: the position of a centre's slice along the normal, from the tube's mean: a
  tube whose sections drift across the slab, shading or a fill that changes along it, a
  tube off its model direction), likewise shared across slices.

The covariance is then held to at least the **delete-one-slice jackknife**'s
(:func:`_slice_jackknife_excess`): errors that a few slices carry of their own (the
sections at a tube end, an air pocket, a slab edge) are spread by the components above
over every centre and do not show as such, yet tilt the pose; the jackknife holds the
slices independent of each other and nothing more, and where it exceeds its expectation
under the components (Roy's largest root beyond its 95 % quantile) the excess is added.

The pose covariance is then the sandwich ``(J^T J)^-1 J^T E J (J^T J)^-1`` (whitened
``J``), ``E`` the estimated error covariance. Only the fit's inliers count, so a
rejected outlier neither inflates nor deflates the noise.

What the bound covers, and what it does not
--------------------------------------------
It covers image noise and per-tube errors that vary from tube to tube like random
draws. It does **not** cover errors the residuals cannot show: any error pattern
that a pose change absorbs leaves no residual at all. A frame that differs from its
model (an as-built frame; calibrate it, :mod:`zframe.calibration`) is systematic, not
noise: its per-tube part inflates the tube term (so the bound widens honestly for an
uncalibrated frame), but the part of it that mimics a rigid motion (the whole frame
shifted or turned against its nominal model), a scale or gradient non-linearity
error of the scanner, a slice position error, a common shift of every centre
(intensity shading across the whole frame moves every centroid the same way), or a
wrong tube labelling are not in the bound. A frame calibrated by ``zframe calibrate``
carries its own parameter covariance; that error is shared by every scan localized
with the model (it is not in the residuals either) and is propagated into the pose
covariance as a known term, for the parameters the calibration determined (tube
parameters left near nominal by its prior are, as in a nominal model, not covered). The bound is first order (valid
while the errors are small compared with the frame) and is the covariance of the
multi-slice least-squares pose; line-fit and single-image poses are less efficient
estimates of the same centres, so for them it is optimistic.

Parameters and spaces
---------------------
The pose ``frame_to_lps`` (frame mm -> LPS mm) is perturbed as
``R' = exp([w]x) R``, ``t' = t + dt``: ``w`` a small rotation vector about the LPS
axes (radians) applied after the pose, ``dt`` the shift of the frame origin in LPS
(mm). ``covariance`` is that of ``(w, dt)``; ``rotation_sd_deg`` and
``translation_sd_mm`` are the square roots of its diagonal, about / along LPS x, y, z.
The target is given in frame coordinates (mm); its error is in LPS.

``tre_rms_mm`` is the square root of the target covariance's trace. ``tre_95_mm`` is
the 95 % quantile of the length of a Gaussian 3D error with that covariance (from a
fixed quasi-random sample: deterministic, relative error below 0.1 %), widened
because the covariance is itself estimated from the residuals: by
``sqrt(3 F_0.95(3, nu) / chi2_0.95(3))``, the exact factor for an isotropic error,
with ``nu`` the Satterthwaite effective degrees of freedom of the target variance
(``dof``; from the variance-component estimates' own covariance). With many centres
and independent noise the factor is about 1.02; when a per-tube error dominates,
only the tubes count (``nu`` ~ 8 for z001) and it is about 1.25.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from .as_built import deviated_frame
from .geometry import FrameModel, load_frame
from .solving import SOLVERS, Observations, ResidualModel, in_plane_residuals_mm
from .solving import whitening as _solver_whitening
from .transform import RigidTransform

__all__ = [
    "DEFAULT_TARGET_FRAME_MM",
    "error_components",
    "variance_components",
    "PoseUncertainty",
    "UncertaintyParams",
    "fit_uncertainty",
    "localization_uncertainty",
    "observations_from_localization",
    "pose_uncertainty",
    "tre_quantile_mm",
]

#: Default TRE target: 100 mm along frame +z from the frame origin (frame mm), where a
#: needle guide typically sits relative to the Z-frame.
DEFAULT_TARGET_FRAME_MM = (0.0, 0.0, 100.0)

#: Fewest inlier centres with an uncertainty: 2N residuals must exceed the 6 parameters.
_MIN_CENTRES = 4
#: A tube kind's noise is measured apart from the other's with at least this many centres.
_MIN_GROUP_CENTRES = 4
#: The per-tube error is estimated when some tube is seen in at least this many slices
#: (two centres always lie on a line: no residual shows it).
_TUBE_MIN_SLICES = 3
#: Fewest slices for the delete-one-slice jackknife (:func:`_slice_jackknife_excess`): with
#: fewer its own degrees of freedom (slices - 1) are too few to say anything.
_JACKKNIFE_MIN_SLICES = 4
#: False-alarm probability of the jackknife's excess over the model (family-wise over the
#: 6 pose directions): below it the slices show nothing the model does not, and the
#: model's estimate (more degrees of freedom) stands alone.
_JACKKNIFE_ALPHA = 0.05
#: Draws and seed of the largest-root quantile's fixed Monte-Carlo sample.
_ROOT_SAMPLES, _ROOT_SEED = 4000, 20261221
#: That quantile for ``p = 6`` (the pose's parameters) and ``dof`` = 3, 4, ... (4 to
#: 64 slices), as the fixed sample gives it (:func:`_sampled_largest_root_quantile`;
#: tests/test_uncertainty_tables.py checks them, bit for bit): drawing the sample costs
#: 15-40 ms per ``dof`` in every new process.
_ROOT_QUANTILES_P6_FROM_DOF = 3
_ROOT_QUANTILES_P6 = (
    6.515614430779827, 5.341574346481971, 4.75961221290735, 4.387105547596206,
    4.053772554434482, 3.7541757735780976, 3.5881178100098903, 3.4378888070631333,
    3.309034297449039, 3.1616271988470004, 3.081062526362064, 2.992023690675016,
    2.8513128514870942, 2.817408729776248, 2.734503821308722, 2.6617341127323573,
    2.5953774018572546, 2.560211154303573, 2.5386592187372705, 2.4647808566683733,
    2.451226632116556, 2.384072568002542, 2.377006443846612, 2.3434229948188636,
    2.307687767584882, 2.2769713504075315, 2.253669525096244, 2.2178354903295903,
    2.196943456866724, 2.177347772403341, 2.1529561286047567, 2.1307715642992355,
    2.115878424573612, 2.1013886504448456, 2.0705214133347933, 2.0528830694200804,
    2.0401412274367607, 2.039121914932788, 2.014326448560649, 2.009013800838924,
    1.9840572078699554, 1.9876219159854334, 1.9620047541866055, 1.9449382672472475,
    1.937270062271374, 1.9311160832867489, 1.9160022390723128, 1.908296359113162,
    1.8900853140009737, 1.8817144765942744, 1.882802716254973, 1.867893772821004,
    1.859553754709553, 1.8557772733925921, 1.835586154313163, 1.833366552092304,
    1.8253569791915296, 1.8128784043610997, 1.809348227468816, 1.8059486535797569,
    1.792194183191305,
)
#: Condition number of the normal matrix beyond which the centres do not determine the
#: pose (its covariance would be meaningless).
_MAX_CONDITION = 1e12

#: Quasi-random sample size of the TRE quantile (2^16; Sobol, fixed).
_N_QUANTILE_SAMPLES = 1 << 16
#: That sample, the first 2^16 points of ``scipy.stats.qmc.Sobol(3, scramble=True,
#: seed=20240611)`` (30 bits), given by its generator: the random digital shift and the
#: first 16 scrambled direction numbers of each of the 3 dimensions (scipy's
#: ``Sobol._shift`` and ``Sobol._sv[:, :16]``). Held here so that a localization does not
#: import scipy.stats (about 0.4 s of CPU and 40 MB per process) for a fixed sample;
#: tests/test_footprint.py checks that it is scipy's, bit for bit.
_SOBOL_BITS = 30
_SOBOL_SHIFT = (0x0FCAB4EC, 0x0C8B39B2, 0x0C19B435)
_SOBOL_DIRECTIONS = (
    (0x315E29EB, 0x1B681A9D, 0x0C71C117, 0x04027E9F, 0x02CFBEB4, 0x019BA353,
     0x00E4AA74, 0x0055636C, 0x002A5AEC, 0x001AA662, 0x000D84E0, 0x00050F3A,
     0x0002CE52, 0x0001C7C0, 0x00009A7F, 0x0000739A),
    (0x3035DEBF, 0x2F7FBABE, 0x39A0EC4E, 0x20068C14, 0x33D2A0F4, 0x2D0D829D,
     0x3AB016E2, 0x22C99932, 0x300985A2, 0x2F57C29C, 0x39901DCD, 0x2027F756,
     0x33ED61F9, 0x2D270F34, 0x3A83FFD7, 0x22EACB8E),
    (0x2825459C, 0x35B29E5F, 0x10E48C22, 0x2F4970B0, 0x3A0A8584, 0x1990D190,
     0x2BB4F977, 0x345ED8FC, 0x121BED80, 0x2C045EB7, 0x3B4D4FEE, 0x1B254680,
     0x283B3449, 0x3582B2D6, 0x10CFF16B, 0x2F5C625A),
)


@dataclass(frozen=True)
class UncertaintyParams:
    """How the pose's uncertainty is measured (see the module docstring).

    Attributes
    ----------
    group_by_kind : bool
        Measure the centre noise separately for parallel and diagonal tubes (their
        sections are measured differently well); false: one scale for all centres.
    tube_effect : bool
        Also estimate an error shared by all centres of one tube, the same in every
        slice (intensity shading, a tube off its model position): it does not average
        down over slices.
    slice_jackknife : bool
        Also hold the covariance to at least the delete-one-slice jackknife's (errors of
        a few slices' own that the variance components spread over all centres: cut
        sections at a tube end, an air pocket; see :func:`_slice_jackknife_excess`).
    """

    group_by_kind: bool = True
    tube_effect: bool = True
    slice_jackknife: bool = True


@dataclass(frozen=True, eq=False)
class PoseUncertainty:
    """The error bar of one pose (frame -> LPS); see the module docstring for the model.

    Attributes
    ----------
    covariance : (6, 6) ndarray
        Covariance of ``(w, dt)``: rotation vector about LPS x, y, z (rad) applied after
        the pose, then shift of the frame origin in LPS (mm). Units rad^2, rad mm, mm^2.
    frame_to_lps : RigidTransform
        The pose it belongs to (frame mm -> LPS mm).
    target_frame_mm : (3,) ndarray
        The TRE target, frame coordinates (mm).
    target_lps_mm : (3,) ndarray
        The target mapped by the pose (LPS mm).
    target_covariance_lps : (3, 3) ndarray
        Covariance of the target's LPS position, mm^2.
    translation_sd_mm : (3,) ndarray
        SD of the frame origin along LPS x, y, z, mm.
    rotation_sd_deg : (3,) ndarray
        SD of the rotation about LPS x, y, z, degrees.
    tre_rms_mm : float
        RMS of the target's 3D error, mm.
    tre_95_mm : float
        95 % bound of the target's 3D error, mm (Gaussian quantile of the target
        covariance, widened for the estimated noise scales' degrees of freedom).
    noise_sd_mm : dict
        Measured noise SD of one in-plane centre coordinate by tube kind
        (``"parallel"``, ``"diagonal"``), mm: the RMS of the inlier residual
        components over their degrees of freedom.
    tube_sd_mm : float
        Measured SD of an error shared by all centres of one tube (per in-plane axis,
        mm): a per-tube offset that the same in every slice, which does not average
        down over slices (0 when the residuals show none, or no tube is seen in 3+
        slices).
    n_centres : int
        Inlier centres used.
    dof : float
        Effective degrees of freedom of the target's estimated variance (Satterthwaite;
        about ``2 n_centres - 6`` when independent noise dominates, about the number of
        tubes when the per-tube error does): the fewer, the wider ``tre_95_mm``.
    """

    covariance: np.ndarray
    frame_to_lps: RigidTransform
    target_frame_mm: np.ndarray
    target_lps_mm: np.ndarray
    target_covariance_lps: np.ndarray
    translation_sd_mm: np.ndarray
    rotation_sd_deg: np.ndarray
    tre_rms_mm: float
    tre_95_mm: float
    noise_sd_mm: dict = field(default_factory=dict)
    tube_sd_mm: float = 0.0
    n_centres: int = 0
    dof: float = 0.0
    parts: object = field(default=None, repr=False)

    def to_dict(self) -> dict:
        """The JSON ``uncertainty`` block (mm, degrees)."""
        return {
            "target_frame_mm": [float(v) for v in self.target_frame_mm],
            "translation_sd_mm": [round(float(v), 6) for v in self.translation_sd_mm],
            "rotation_sd_deg": [round(float(v), 6) for v in self.rotation_sd_deg],
            "tre_rms_mm": round(float(self.tre_rms_mm), 6),
            "tre_95_mm": round(float(self.tre_95_mm), 6),
            "noise_sd_mm": {k: round(float(v), 6) for k, v in self.noise_sd_mm.items()},
            "tube_sd_mm": round(float(self.tube_sd_mm), 6),
            "n_centres": int(self.n_centres),
            "dof": round(float(self.dof), 2) if np.isfinite(self.dof) else None,
            "axes": "LPS",
        }

    def at_target(self, target_frame_mm) -> PoseUncertainty:
        """The same pose covariance, with the TRE figures for another target (frame mm)."""
        return _summary(self.parts, self.frame_to_lps, target_frame_mm, self.noise_sd_mm,
                        self.tube_sd_mm, self.n_centres)


def with_estimator_offset(u: PoseUncertainty, best_pose: RigidTransform) -> PoseUncertainty:
    """The uncertainty of a pose from a less efficient estimator (line-fit, single-image).

    The covariance above is that of the maximum-likelihood (multi-slice) fit of the same
    centres; another estimator's pose sits some way from it (a bias of its own, e.g. the
    closed form's on a tilted frame). That offset ``d`` (in the ``(w, dt)`` parameters,
    from ``best_pose`` to ``u.frame_to_lps``) is added as a known error component,
    ``d d^T``, so the bound covers it.
    """
    pose = u.frame_to_lps
    w = (pose @ best_pose.inverse()).as_rotvec()  # the rotation R R_best^T, about the LPS axes
    d = np.concatenate([w, pose.translation - best_pose.translation])
    p = u.parts
    k = len(p.scales)
    scale_cov = np.zeros((k + 1, k + 1))
    scale_cov[:k, :k] = p.scale_cov
    parts = _Parts(np.append(p.scales, 1.0), scale_cov, np.concatenate([p.unit_covs, np.outer(d, d)[None]]))
    return _summary(parts, pose, u.target_frame_mm, u.noise_sd_mm, u.tube_sd_mm, u.n_centres)


# ---------------------------------------------------------------------- helpers


def _target_jacobian(pose: RigidTransform, target_frame: np.ndarray) -> np.ndarray:
    """d(target LPS) / d(w, dt): ``[-[R p]x, I]`` (3 x 6)."""
    p = pose.rotation @ target_frame
    skew = np.array([[0.0, -p[2], p[1]], [p[2], 0.0, -p[0]], [-p[1], p[0], 0.0]])
    return np.hstack([-skew, np.eye(3)])


def _whitening(pose: RigidTransform, frame: FrameModel, obs: Observations) -> np.ndarray:
    """The 2x2 whitening maps the multi-slice solver used (same rule, same code)."""
    return _solver_whitening(pose, frame, obs)


def _sobol_sample() -> np.ndarray:
    """The fixed ``(N, 3)`` scrambled Sobol' sample in [0, 1) (see ``_SOBOL_DIRECTIONS``):
    point ``i`` is the shift XOR the direction numbers of the bits set in the Gray code
    of ``i`` (the order scipy draws in), times ``2**-30``."""
    n = _N_QUANTILE_SAMPLES
    directions = np.array(_SOBOL_DIRECTIONS, dtype=np.uint32).T  # (16, 3)
    if n > 1 << len(directions):
        raise ValueError(f"the generator holds {1 << len(directions)} points, not {n}")
    # Gray codes of consecutive i differ in the bit of i's lowest set bit: each point is
    # the previous one XOR that bit's direction numbers (integers: exact).
    index = np.arange(1, n, dtype=np.int64)
    lowest = np.log2(index & -index).astype(np.intp)  # exact: powers of two
    steps = np.vstack([np.array(_SOBOL_SHIFT, dtype=np.uint32)[None], directions[lowest]])
    points = np.bitwise_xor.accumulate(steps, axis=0)
    return points * (1.0 / 2**_SOBOL_BITS)


@lru_cache(maxsize=1)
def _normal_samples_sq() -> np.ndarray:
    """Squares of a fixed (N, 3) quasi-random standard normal sample."""
    from .scipy_ufuncs import ndtri  # scipy.stats.norm.ppf, without importing scipy.stats

    z = ndtri(np.clip(_sobol_sample(), 1e-12, 1 - 1e-12))
    out = z * z
    out.setflags(write=False)
    return out


def _order_statistics(x: np.ndarray, i: int, j: int) -> tuple[float, float]:
    """The ``i``-th and ``j``-th smallest values of ``x`` (``i <= j``), exactly: from the
    values above a bound that a 1-in-16 subsample puts safely below them, when enough
    of them are below it; else from all of ``x``."""
    n = len(x)
    sub = x[::16]
    lo = int(max(0, (i / n) * len(sub) - 8))
    bound = np.partition(sub, lo)[lo] if lo < len(sub) else -np.inf
    below = int(np.count_nonzero(x < bound))
    if below <= i:
        top = np.partition(x[x >= bound], [i - below, j - below])
        return float(top[i - below]), float(top[j - below])
    part = np.partition(x, [i, j])
    return float(part[i]), float(part[j])


def tre_quantile_mm(cov3: np.ndarray, q: float = 0.95) -> float:
    """The ``q`` quantile of ``|e|`` for a 3D Gaussian error ``e ~ N(0, cov3)`` (mm).

    ``|e|^2`` is a weighted sum of three chi-square(1) variables, the weights being the
    eigenvalues of ``cov3``; the quantile is read from a fixed quasi-random sample.

    >>> round(tre_quantile_mm(np.eye(3)), 3)   # chi(3) 95 %: sqrt(7.815) = 2.795
    2.795
    >>> round(tre_quantile_mm(np.diag([1.0, 0, 0])), 2)   # |N(0,1)| 95 %: 1.96
    1.96
    """
    lam = np.clip(np.linalg.eigvalsh(np.asarray(cov3, float)), 0.0, None)
    x = _normal_samples_sq() @ lam
    # numpy.quantile's default (linear) rule, from the two order statistics around it.
    pos = q * (len(x) - 1)
    i = int(np.floor(pos))
    j = min(i + 1, len(x) - 1)
    a, b = _order_statistics(x, i, j)
    frac = pos - i
    value = a + (b - a) * frac if frac < 0.5 else b - (b - a) * (1.0 - frac)
    return float(np.sqrt(value))



def _kind(tube) -> str:
    return tube.kind or ("parallel" if tube.is_parallel else "diagonal")


@dataclass(frozen=True, eq=False)
class _Component:
    """One error covariance structure ``C`` (whitened, ``2n x 2n``), kept in the form its
    products need: ``diag`` (``C = diag(d)``) or ``basis`` (``C = V V^T``, a few columns),
    so that nothing here costs more than ``n^2`` times a few."""

    name: str
    diag: np.ndarray | None = None
    basis: np.ndarray | None = None

    def times(self, x: np.ndarray) -> np.ndarray:
        """``C @ x`` for ``x`` of ``2n`` rows."""
        if self.diag is not None:
            return self.diag[:, None] * x
        return self.basis @ (self.basis.T @ x)

    def dense(self) -> np.ndarray:
        return np.diag(self.diag) if self.diag is not None else self.basis @ self.basis.T

    def quad(self, r: np.ndarray) -> float:
        """``r^T C r``."""
        return float(r @ (self.diag * r)) if self.diag is not None else float(np.sum((self.basis.T @ r) ** 2))

    def trace_with(self, other: _Component) -> float:
        """``tr(C D)``."""
        if self.diag is not None and other.diag is not None:
            return float(self.diag @ other.diag)
        if self.diag is not None or other.diag is not None:
            d, v = (self.diag, other.basis) if self.diag is not None else (other.diag, self.basis)
            return float(d @ np.sum(v * v, axis=1))
        return float(np.sum((self.basis.T @ other.basis) ** 2))


def _error_components(frame, obs: Observations, w: np.ndarray, kind: np.ndarray, group_by_kind: bool,
                      tube_effect: bool) -> list[_Component]:
    """The covariance structures (whitened, ``2n x 2n``) whose scales are estimated.

    ``parallel`` / ``diagonal`` (or ``all``): independent errors of each centre, with the
    relative covariance the solver assumed. ``tube``: an error shared by every centre
    of one tube (a shift of that tube's centres, the same in every slice, in the slice
    axes; mm^2 before whitening), included when some tube is seen in 3+ slices: ``W_i
    W_j^T`` for centres ``i``, ``j`` of one tube, i.e. ``V V^T`` with two columns per
    tube holding the rows of its centres' whitening maps.
    """
    n = len(obs)
    comps = []
    groups = [g for g in ("parallel", "diagonal") if (kind == g).any()] if group_by_kind else []
    # A group needs enough residuals of its own to be measured apart from the others.
    if len(groups) < 2 or min(int((kind == g).sum()) for g in groups) < _MIN_GROUP_CENTRES:
        groups = []
    if groups:
        for g in groups:
            comps.append(_Component(g, diag=np.repeat((kind == g).astype(float), 2)))
    else:
        comps.append(_Component("all", diag=np.ones(2 * n)))
    if tube_effect:
        counts = np.bincount(obs.tube, minlength=len(frame.tubes))
        if counts.max() >= _TUBE_MIN_SLICES:
            tubes = np.unique(obs.tube)
            basis = np.zeros((n, 2, len(tubes), 2))
            basis[np.arange(n), :, np.searchsorted(tubes, obs.tube), :] = w
            comps.append(_Component("tube", basis=basis.reshape(2 * n, 2 * len(tubes))))
            # The same per tube, growing linearly along the slab normal (mm per mm of
            # the slice's position from the tube's mean): a tube whose sections drift
            # across the slab (shading or a fill that changes along it, a tube off its
            # model direction). Only for tubes in 3+ slices (a line through two centres
            # leaves no residual).
            pos = np.einsum("ni,ni->n", obs.plane_point_lps, obs.normal)
            slope = np.zeros((n, 2, len(tubes), 2))
            mean_pos = np.zeros(len(frame.tubes))
            for t in tubes[counts[tubes] >= _TUBE_MIN_SLICES]:  # each tube's mean position, tube by tube
                mean_pos[t] = pos[obs.tube == t].mean()
            rows = np.flatnonzero(counts[obs.tube] >= _TUBE_MIN_SLICES)
            slope[rows, :, np.searchsorted(tubes, obs.tube[rows]), :] = (
                w[rows] * (pos[rows] - mean_pos[obs.tube[rows]])[:, None, None])
            comps.append(_Component("tube slope", basis=slope.reshape(2 * n, 2 * len(tubes))))
    return comps


def error_components(frame: FrameModel, obs: Observations, w: np.ndarray, group_by_kind: bool = True,
                     tube_effect: bool = True) -> list[_Component]:
    """The error covariance structures of :func:`pose_uncertainty` for centres ``obs``
    (LPS mm) with whitening maps ``w`` ``(N, 2, 2)``: whitened, ``2N x 2N``, as objects
    with ``times(x)`` (``C @ x``), ``quad(r)`` and ``dense()``; their scales come from
    :func:`variance_components`."""
    kind = np.array([_kind(t) for t in frame.tubes])[obs.tube]
    return _error_components(frame, obs, w, kind, group_by_kind, tube_effect)


def variance_components(res: np.ndarray, jac: np.ndarray, components) -> tuple[np.ndarray, np.ndarray]:
    """The scales of ``components`` measured from whitened residuals ``res`` of a fit
    with whitened Jacobian ``jac`` (``2N x 6``), and their covariance (unbiased moment
    estimates; see :func:`pose_uncertainty`). ``components``: a list, or a
    :class:`ComponentSet` of them (which keeps what does not depend on the fit, for many
    fits of the same centres); ``res`` ``(S, 2N)`` and ``jac`` ``(S, 2N, p)``: ``S``
    fits at once, ``(S, K)`` scales and ``(S, K, K)`` covariances (each the same, bit for
    bit, as alone)."""
    cs = components if isinstance(components, ComponentSet) else ComponentSet(components)
    if np.ndim(res) == 1:
        scales, cov = _variance_components(np.asarray(res)[None], np.asarray(jac)[None], cs)
        return scales[0], cov[0]
    return _variance_components(np.asarray(res), np.asarray(jac), cs)


#: A :class:`ComponentSet` keeps its dense ``2N x 2N`` matrices up to this size (bytes
#: each): every split of a short slab's motion test reuses them, while a long slab's
#: (hundreds of centres) are made again per split rather than held (memory, issue 21).
_DENSE_KEPT_BYTES = 1 << 17


class ComponentSet:
    """Error components (:func:`error_components`) with what their variance-component
    estimates need whatever the fit: ``tr(C_j C_k)`` and each dense ``C_k``, computed
    once (a motion test estimates the scales of one set for every split)."""

    def __init__(self, components):
        self.components = list(components)
        self._pair = None
        self._dense = {}

    def __len__(self) -> int:
        return len(self.components)

    def __iter__(self):
        return iter(self.components)

    def __getitem__(self, k):
        return self.components[k]

    @property
    def pair_traces(self) -> np.ndarray:
        """``tr(C_j C_k)`` (K x K)."""
        if self._pair is None:
            self._pair = _pair_traces(self.components, None)
        return self._pair

    def dense(self, k: int) -> np.ndarray:
        """``C_k`` as a ``2N x 2N`` matrix (kept when at most :data:`_DENSE_KEPT_BYTES`)."""
        if k in self._dense:
            return self._dense[k]
        out = self.components[k].dense()
        if out.nbytes <= _DENSE_KEPT_BYTES:
            self._dense[k] = out
        return out


def _variance_components(res: np.ndarray, jac: np.ndarray, cs: ComponentSet) -> tuple[np.ndarray, np.ndarray]:
    """Unbiased moment (MINQUE-like) estimates of the scales of the error components,
    and their covariance, for ``S`` fits at once (``res`` ``(S, 2N)``, ``jac`` ``(S, 2N,
    p)``; every product a stacked one, fit by fit the same as alone).

    For residuals ``r = M e`` (``M = I - J (J^T J)^-1 J^T``) and an error covariance
    ``E = sum_k s_k C_k``, ``E[r^T C_j r] = sum_k s_k tr(C_j M C_k M)``: one linear
    equation per component, solved exactly; a component whose estimate comes out
    negative (the residuals show no sign of it) is set to 0 and the others are
    re-estimated without it. For Gaussian errors ``cov(r^T C_j r, r^T C_k r) =
    2 tr(C_j M E M C_k M E M)``, which gives the covariance of the estimates (used for
    the effective degrees of freedom of the bound). With ``H = Q Q^T`` (``Q`` an
    orthonormal basis of ``J``'s columns), ``tr(C_j M C_k M) = tr(C_j C_k) - 2 tr(Q^T C_j
    C_k Q) + tr(Q^T C_j Q Q^T C_k Q)``: products with the few columns of ``Q``.
    """
    components = cs.components
    q, _ = np.linalg.qr(jac)  # (S, 2N, p)
    qt = np.swapaxes(q, -1, -2)
    k_n, n_s = len(components), len(res)
    cq = np.stack([c.times(q) for c in components], axis=1)  # (S, K, 2N, p): C_k Q
    qcq = qt[:, None] @ cq  # (S, K, p, p): Q^T C_k Q
    flat_cq, flat_qcq = cq.reshape(n_s, k_n, -1), qcq.reshape(n_s, k_n, -1)
    a = (cs.pair_traces - 2.0 * (flat_cq @ np.swapaxes(flat_cq, -1, -2))
         + flat_qcq @ np.swapaxes(flat_qcq, -1, -2))
    scales = np.zeros((n_s, k_n))
    scale_cov = np.zeros((n_s, k_n, k_n))
    groups: dict = {}  # fits by their active components
    a_invs = []
    first = np.linalg.svd(a)  # every fit's first SVD (all components active) at once
    for s in range(n_s):
        b = np.array([c.quad(res[s]) for c in components])
        scales[s], active, a_inv = _nonnegative_scales(a[s], b, tuple(x[s] for x in first))
        a_invs.append(a_inv)
        if active:
            groups.setdefault(tuple(active), []).append(s)
    for active, fits in groups.items():
        # M E M (E = sum_k s_k C_k, M = I - Q Q^T), symmetric.
        e = np.stack([sum(scales[s, k] * cs.dense(k) for k in active) for s in fits])
        qf, qtf = q[fits], qt[fits]
        eq = e @ qf
        h = (eq - 0.5 * (qf @ (qtf @ eq))) @ qtf  # M E M = E - h - h^T (Q^T E Q symmetric)
        mem = e - h - np.swapaxes(h, -1, -2)
        mem = 0.5 * (mem + np.swapaxes(mem, -1, -2))
        sub = [components[k] for k in active]
        q_cov = 2.0 * _pair_traces(sub, mem)  # 2 tr(C_j MEM C_k MEM)
        for i, s in enumerate(fits):
            if len(active) == k_n:
                scale_cov[s] = a_invs[s] @ q_cov[i] @ a_invs[s].T
            else:
                scale_cov[s][np.ix_(active, active)] = a_invs[s] @ q_cov[i] @ a_invs[s].T
    return scales, scale_cov


def _nonnegative_scales(a: np.ndarray, b: np.ndarray, svd_a=None) -> tuple[np.ndarray, list, np.ndarray]:
    """Solve ``a s = b`` for the scales (least squares, minimum norm), dropping the most
    negative component and re-solving until none is negative: ``(scales, active,
    pinv(a[active, active]))``. One SVD per active set (``numpy.linalg.lstsq``'s and
    ``pinv``'s cutoffs: ``eps max(shape)`` and ``1e-15`` of the largest singular value);
    ``svd_a``: ``numpy.linalg.svd(a)`` when the caller has it."""
    k_n = len(b)
    active = list(range(k_n))
    scales = np.zeros(k_n)
    while active:
        sub_a = a if len(active) == k_n else a[active][:, active]
        u, sv, vt = svd_a if svd_a is not None and len(active) == k_n else np.linalg.svd(sub_a)
        values = sv.tolist()
        top = values[0] if values else 0.0
        cut_ls, cut_pi = np.finfo(float).eps * len(active) * top, 1e-15 * top
        inv_ls = np.array([1.0 / x if x > cut_ls else 0.0 for x in values])
        sub = vt.T @ (inv_ls * (u.T @ b[active]))
        if (sub >= 0).all():
            scales[active] = sub
            inv_pi = np.array([1.0 / x if x > cut_pi else 0.0 for x in values])
            return scales, active, (vt.T * inv_pi) @ u.T
        # Drop the most negative component (the residuals show no sign of it), re-solve.
        active.pop(int(np.argmin(sub)))
    return scales, active, np.zeros((0, 0))


def _pair_traces(components: list, x: np.ndarray | None) -> np.ndarray:
    """``tr(C_j X C_k X)`` for every pair of ``components`` (``X`` symmetric ``2N x 2N``,
    or a stack of them ``(S, 2N, 2N)``; ``None``: the identity, ``tr(C_j C_k)``), from
    their diagonal and low-rank forms: ``d_j^T (X o X) d_k``, ``d^T rowsq(X V)``,
    ``|V_j^T X V_k|_F^2``; nothing larger than ``X`` is formed."""
    k_n = len(components)
    di = [i for i, c in enumerate(components) if c.diag is not None]
    bi = [i for i, c in enumerate(components) if c.diag is None]
    n_d = len(di)
    out = np.empty((() if x is None else x.shape[:-2]) + (k_n, k_n))
    if di:
        d = np.array([components[i].diag for i in di])
        out[..., :n_d, :n_d] = (d if x is None else d @ (x * x)) @ d.T
    if bi:
        allv = np.hstack([components[i].basis for i in bi])
        xv = allv if x is None else x @ allv  # X V, every basis' columns side by side
        starts = np.cumsum([0] + [components[i].basis.shape[1] for i in bi[:-1]])
        if di:
            rowsq = np.add.reduceat(xv * xv, starts, axis=-1)  # (2N, B): |row of X V_b|^2
            out[..., :n_d, n_d:] = d @ rowsq
            out[..., n_d:, :n_d] = np.swapaxes(out[..., :n_d, n_d:], -1, -2)
        gram = allv.T @ xv  # blocks V_j^T X V_k
        out[..., n_d:, n_d:] = np.add.reduceat(np.add.reduceat(gram * gram, starts, axis=-2), starts, axis=-1)
    order = di + bi
    if order != list(range(k_n)):  # back to the components' own order
        back = np.argsort(order)
        out = out[..., back, :][..., :, back]
    return out

# ---------------------------------------------------------------------- main entry


def pose_uncertainty(
    frame: FrameModel | str,
    observations: Observations,
    pose: RigidTransform,
    inliers=None,
    target_frame_mm=DEFAULT_TARGET_FRAME_MM,
    whitening: np.ndarray | None = None,
    group_by_kind: bool = True,
    tube_effect: bool = True,
    slice_jackknife: bool = True,
) -> PoseUncertainty:
    """The covariance of a fitted pose and the TRE at a target (module docstring).

    Parameters
    ----------
    frame : FrameModel or str
        The frame model the pose was fitted with (frame mm).
    observations : Observations
        The tube-labelled centres (LPS mm), as given to the solver.
    pose : RigidTransform
        The fitted pose, frame -> LPS (mm).
    inliers : (N,) bool, optional
        The centres the fit kept (default: all).
    target_frame_mm : (3,) array_like
        TRE target in frame coordinates, mm (default 100 mm along frame +z).
    whitening : (N, 2, 2) ndarray, optional
        Maps from a centre's in-plane residual to its whitened residual, as the solver
        used them; default: the multi-slice solver's own rule (detection covariances,
        else the section-shape model).
    group_by_kind : bool
        Measure the noise scale separately for parallel and diagonal tubes (default);
        false: one scale for all centres.
    tube_effect : bool
        Also estimate an error shared by all centres of a tube (constant across slices:
        intensity shading, a tube off its model position), default true.
    slice_jackknife : bool
        Hold the covariance to at least the delete-one-slice jackknife's, direction by
        direction (default true; 4+ slices).

    Returns
    -------
    PoseUncertainty

    Raises
    ------
    ValueError
        Fewer than 4 inlier centres (no residual degrees of freedom), or observations
        that do not determine the pose (singular normal matrix).
    """
    frame = load_frame(frame)
    target = target_point(target_frame_mm)
    n_all = len(observations)
    keep = np.ones(n_all, bool) if inliers is None else np.asarray(inliers, bool)
    if keep.shape != (n_all,):
        raise ValueError(f"inliers must be a boolean mask of length {n_all}")
    w_all = _whitening(pose, frame, observations) if whitening is None else np.asarray(whitening, float)
    obs = observations.select(keep)
    w = w_all[keep]
    n = len(obs)
    if n < _MIN_CENTRES:
        raise ValueError(f"pose uncertainty needs at least 4 centres (2N > 6 residuals), got {n}")
    # Whitened residuals and Jacobian (rows: 2 per centre).
    res, jac = ResidualModel(frame, obs).with_jacobian(pose.rotation, pose.translation, pose.translation)
    res = np.einsum("nij,nj->ni", w, res).ravel()
    jac = np.einsum("nij,njk->nik", w, jac).reshape(2 * n, 6)
    # The residual changes by -J dx for a change dx of the pose (r = measured - predicted):
    # the sign does not matter for the covariance.
    jtj = jac.T @ jac
    if np.linalg.cond(jtj) > _MAX_CONDITION:
        raise ValueError("the centres do not determine all 6 pose parameters (singular normal matrix)")
    jtj_inv = np.linalg.inv(jtj)
    kind = np.array([_kind(t) for t in frame.tubes])[obs.tube]
    components = _error_components(frame, obs, w, kind, group_by_kind, tube_effect)
    scales, scale_cov = variance_components(res, jac, components)
    # Pose covariance per unit scale of each component: (J^T J)^-1 J^T C_k J (J^T J)^-1.
    parts = jtj_inv @ (jac.T @ np.stack([c.times(jac) for c in components])) @ jtj_inv
    parts = 0.5 * (parts + np.transpose(parts, (0, 2, 1)))
    noise_sd, tube_sd = {}, 0.0
    for sc, name in zip(scales, (c.name for c in components)):
        if name == "tube":
            tube_sd = float(np.sqrt(sc))
        elif name == "tube slope":
            continue
        else:
            # In mm: undo the whitening's average gain so the figure reads as a centre error.
            wg = w if name == "all" else w[kind == name]
            gain2 = float(np.mean(np.einsum("nij,nij->n", wg, wg)) / 2.0)
            noise_sd[name] = float(np.sqrt(sc / gain2))
    if slice_jackknife:  # errors the variance components miss, as the slices show them
        excess = _slice_jackknife_excess(res, jac, jtj, obs.slice_index, scales, components)
        if excess is not None:
            cov_excess, dof_excess = excess
            parts = np.concatenate([parts, cov_excess[None]])
            scales = np.r_[scales, 1.0]
            scale_cov = np.pad(scale_cov, ((0, 1), (0, 1)))
            scale_cov[-1, -1] = 2.0 / dof_excess  # a chi-square of dof_excess degrees, scaled
    model = _model_covariance(frame, obs, pose, w, jac, jtj_inv)
    if model is not None:  # a calibrated frame's own error: known, not estimated here
        parts = np.concatenate([parts, model[None]])
        scales = np.r_[scales, 1.0]
        scale_cov = np.pad(scale_cov, ((0, 1), (0, 1)))
    return _summary(_Parts(scales, scale_cov, parts), pose, target, noise_sd, tube_sd, n)


def _slice_jackknife_excess(res: np.ndarray, jac: np.ndarray, jtj: np.ndarray, slice_index: np.ndarray,
                            scales: np.ndarray, components: list) -> tuple[np.ndarray, float] | None:
    """The pose covariance the slices show beyond what the variance components make of
    them: ``(excess, G - 1)``, or None when there is none to speak of, fewer than
    :data:`_JACKKNIFE_MIN_SLICES` slices, or a slice without which the pose is
    undetermined.

    ``V_J`` is the delete-one-slice jackknife covariance of the pose (Shao & Tu, *The
    Jackknife and Bootstrap*, 1995, ch. 2; linearised: without slice ``s`` the pose moves
    by ``d_s = (J^T J - J_s^T J_s)^-1 J_s^T r_s``, the one-step deletion of the
    Gauss-Newton fit), ``V_J = (G - 1) / G sum_s (d_s - mean d)(d_s - mean d)^T`` over
    the ``G`` slices. It assumes nothing about the errors inside a slice (their size,
    shape, correlation) and holds them independent **between** slices only: the
    slice-level counterpart of the cluster-robust sandwich. What ``V_J`` would be if
    the model's slice-to-slice components (the per-kind noise; not the per-tube error,
    which every slice shares and a slice jackknife cannot see) were the whole error is
    computed exactly, ``W = E[V_J]`` (the ``d_s`` are linear in the residuals, whose
    covariance is ``M E M``). In ``W``'s whitened parameters ``V_J`` is about a Wishart
    matrix of ``G - 1`` degrees over ``G - 1`` under the model, so its largest
    eigenvalue is compared with that of such a matrix (:func:`_largest_root_quantile`,
    Roy's largest root); a direction beyond its
    ``1 - _JACKKNIFE_ALPHA`` quantile shows errors the model
    misses, and there ``V_J - W`` is added: where the model's errors are the slices'
    (the home phantoms) nothing is; where some slices carry errors of their own that
    the model spreads over all centres (the sections at a tube end, an air pocket, a
    slab edge: on the issue-23 clinical scans a few end slices' centres 0.1-0.25 mm off
    in one direction, a tilt of the pose that no residual shows as such) what the
    slices show is. Its degrees of freedom are ``G - 1``.
    """
    labels, group = np.unique(np.asarray(slice_index), return_inverse=True)
    g_n = len(labels)
    if g_n < _JACKKNIFE_MIN_SLICES:
        return None
    rows = np.repeat(group, 2)
    n_p = jac.shape[1]
    # Every slice's normal matrix without it, at once: J^T J - J_s^T J_s.
    one_hot = np.zeros((g_n, len(res)))
    one_hot[rows, np.arange(len(res))] = 1.0
    a_without = jtj - (one_hot @ (jac[:, :, None] * jac[:, None, :]).reshape(len(res), -1)).reshape(g_n, n_p, n_p)
    if (np.linalg.cond(a_without) > _MAX_CONDITION).any():
        return None
    gains = np.zeros((g_n, n_p, len(res)))  # d_s = gains[s] @ r: (A_s^-1 J_s^T) in slice s's rows
    gains[rows, :, np.arange(len(res))] = np.einsum("rij,rj->ri", np.linalg.inv(a_without)[rows], jac)
    centred = gains - gains.mean(axis=0)
    dev = centred @ res
    v_jack = (g_n - 1) / g_n * (dev.T @ dev)
    # W = (G-1)/G sum_s C_s M E M C_s^T, E the slice-to-slice components (diagonal).
    e_diag = sum((scales[i] * c.diag for i, c in enumerate(components) if c.diag is not None),
                 np.zeros(len(res)))
    if not np.any(e_diag > 0):
        return None
    q, _ = np.linalg.qr(jac)
    flat = centred.reshape(g_n * n_p, -1)
    cm = flat - (flat @ q) @ q.T  # C M (M = I - Q Q^T)
    cm = cm.reshape(g_n, n_p, -1).transpose(1, 0, 2).reshape(n_p, -1)  # (p, G 2N): every slice's rows side by side
    w_exp = (g_n - 1) / g_n * ((cm * np.tile(e_diag, g_n)) @ cm.T)
    evals_w, evecs_w = np.linalg.eigh(0.5 * (w_exp + w_exp.T))
    if evals_w.min() <= 0:
        return None
    half = evecs_w * np.sqrt(evals_w)  # W = half half^T
    inv_half = evecs_w / np.sqrt(evals_w)
    ratio = inv_half.T @ v_jack @ inv_half
    mu, vec = np.linalg.eigh(0.5 * (ratio + ratio.T))
    limit = _largest_root_quantile(len(mu), g_n - 1)
    over = mu > limit
    if not over.any():
        return None
    qs = half @ vec[:, over]
    excess = (qs * (mu[over] - 1.0)) @ qs.T
    return 0.5 * (excess + excess.T), float(g_n - 1)


def _largest_root_quantile(p: int, dof: int) -> float:
    """The ``1 - _JACKKNIFE_ALPHA`` quantile of the largest eigenvalue of ``Z^T Z / dof``,
    ``Z`` a ``dof x p`` standard normal matrix (Roy's largest root of a Wishart matrix
    with identity scale), from a fixed sample of :data:`_ROOT_SAMPLES` draws (seeded:
    the same number every time; Monte-Carlo error about 1 %): read from
    :data:`_ROOT_QUANTILES_P6` where it holds it, else drawn (once per process)."""
    i = dof - _ROOT_QUANTILES_P6_FROM_DOF
    if p == 6 and 0 <= i < len(_ROOT_QUANTILES_P6):
        return _ROOT_QUANTILES_P6[i]
    return _sampled_largest_root_quantile(p, dof)


@lru_cache(maxsize=64)
def _sampled_largest_root_quantile(p: int, dof: int) -> float:
    """:func:`_largest_root_quantile` from its fixed sample."""
    rng = np.random.default_rng(_ROOT_SEED)
    z = rng.standard_normal((_ROOT_SAMPLES, dof, p))
    roots = np.linalg.eigvalsh(np.einsum("kij,kil->kjl", z, z) / dof)[:, -1]
    return float(np.quantile(roots, 1.0 - _JACKKNIFE_ALPHA))


def _model_covariance(frame, obs, pose, w, jac, jtj_inv) -> np.ndarray | None:
    """Pose covariance (6x6) caused by the error of a calibrated frame model.

    A frame written by ``zframe calibrate`` carries the covariance of its tube
    parameters (``metadata["calibration"]["parameter_covariance"]``: per tube
    ``(o1, o2, a1, a2)``, mm and rad, see :mod:`zframe.calibration`). That error is the
    same for every scan localized with the model, so it is not in the residuals; it
    reaches the pose through the least-squares fit, ``dx = (J^T J)^-1 J^T J_model
    dtheta``. Only the parameters the calibration scans determined ("fitted") count:
    those it left near nominal by the manufacturing-tolerance prior (typically tube
    tilts, from a thin slab) are as unknown as in the nominal model, and, as there, not
    in the bound. ``None`` for a model without a calibration covariance.
    """
    calib = frame.metadata.get("calibration") if isinstance(frame.metadata, dict) else None
    cov = None if not isinstance(calib, dict) else calib.get("parameter_covariance")
    if cov is None:
        return None
    cov = np.asarray(cov, float)
    n_p = 4 * len(frame.tubes)
    if cov.shape != (n_p, n_p) or not np.isfinite(cov).all():
        return None
    status = calib.get("parameter_status")
    if isinstance(status, list) and len(status) == n_p:
        free = np.flatnonzero([st == "fitted" for st in status])
    else:
        free = np.flatnonzero(np.diag(cov) > 0)
    if not len(free):
        return None
    n = len(obs)
    cols = np.zeros((2 * n, len(free)))
    steps = np.where(free % 4 < 2, 1e-4, 1e-6)  # mm for offsets, rad for tilts
    for j, (k, h) in enumerate(zip(free, steps)):
        d = np.zeros(n_p)
        d[k] = h
        rp = in_plane_residuals_mm(pose, deviated_frame(frame, d, metadata=frame.metadata), obs)
        rm = in_plane_residuals_mm(pose, deviated_frame(frame, -d, metadata=frame.metadata), obs)
        cols[:, j] = np.einsum("nij,nj->ni", w, (rp - rm) / (2.0 * h)).ravel()
    b = jtj_inv @ jac.T @ cols
    out = b @ cov[np.ix_(free, free)] @ b.T
    return 0.5 * (out + out.T)


@dataclass(frozen=True, eq=False)
class _Parts:
    """Variance-component scales, their covariance, and the pose covariance per unit
    scale of each component (``(k, 6, 6)``): enough to re-derive any target's bound."""

    scales: np.ndarray
    scale_cov: np.ndarray
    unit_covs: np.ndarray

    @property
    def covariance(self) -> np.ndarray:
        return np.tensordot(self.scales, self.unit_covs, axes=1)

    def effective_dof(self, a: np.ndarray) -> float:
        """Satterthwaite degrees of freedom of the estimated ``tr(A Sigma A^T)``."""
        g = np.array([float(np.trace(a @ c @ a.T)) for c in self.unit_covs])
        v = float(self.scales @ g)
        var_v = float(g @ self.scale_cov @ g)
        return float("inf") if var_v <= 0 or v <= 0 else 2.0 * v * v / var_v


def _summary(parts: _Parts, pose, target_frame_mm, noise_sd, tube_sd, n) -> PoseUncertainty:
    target = target_point(target_frame_mm)
    cov = parts.covariance
    a = _target_jacobian(pose, target)
    cov_t = a @ cov @ a.T
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    dof = parts.effective_dof(a)
    return PoseUncertainty(
        covariance=cov,
        frame_to_lps=pose,
        target_frame_mm=target,
        target_lps_mm=pose.apply(target),
        target_covariance_lps=cov_t,
        translation_sd_mm=sd[3:],
        rotation_sd_deg=np.degrees(sd[:3]),
        tre_rms_mm=float(np.sqrt(max(np.trace(cov_t), 0.0))),
        tre_95_mm=tre_quantile_mm(cov_t, 0.95) * _estimated_scale_factor(dof),
        noise_sd_mm=dict(noise_sd),
        tube_sd_mm=float(tube_sd),
        n_centres=int(n),
        dof=dof,
        parts=parts,
    )


def _estimated_scale_factor(dof: float, q: float = 0.95) -> float:
    """Widening of a 3D Gaussian ``q`` bound whose covariance was estimated with ``dof``
    degrees of freedom: ``sqrt(3 F_q(3, dof) / chi2_q(3))`` (the prediction bound of an
    isotropic error with an estimated scale; 1 for ``dof`` = inf)."""
    from . import scipy_ufuncs as special  # scipy.stats' f.ppf and chi2.ppf, without their overhead

    if not np.isfinite(dof) or dof > 1e6:
        return 1.0
    dof = max(dof, 1.0)
    return float(np.sqrt(3.0 * special.fdtri(3, dof, q) / (2.0 * special.gammaincinv(1.5, q))))


def target_point(target_frame_mm) -> np.ndarray:
    target = np.asarray(target_frame_mm, float).reshape(-1)
    if target.shape != (3,) or not np.isfinite(target).all():
        raise ValueError(f"target_frame_mm must be 3 finite numbers (frame mm), got {target_frame_mm!r}")
    return target


# ---------------------------------------------------------------------- from a Localization


def observations_from_localization(loc, volume=None) -> tuple[Observations, np.ndarray]:
    """The solver's observations of a :class:`~zframe.localization.Localization` and
    which of them the fit kept: ``(observations, inliers)``. (``volume`` is not needed:
    the result keeps its observations; accepted for callers written against the first
    version of this function.)"""
    obs, fit = loc.stages.observations, loc.stages.fit
    if obs is None or fit is None:
        raise ValueError("the localization has no fitted observations")
    return obs, np.asarray(fit.inliers, bool)


def localization_uncertainty(loc, volume, target_frame_mm=DEFAULT_TARGET_FRAME_MM) -> PoseUncertainty | None:
    """:func:`pose_uncertainty` of a successful localization (``None`` when it failed
    or its centres do not determine the pose)."""
    if not loc.ok or loc.pose is None or not loc.fiducials:
        return None
    obs, inliers = observations_from_localization(loc, volume)
    frame = loc.frame_model
    try:
        return pose_uncertainty(frame, obs, loc.pose, inliers, target_frame_mm)
    except ValueError:
        return None


def fit_uncertainty(frame: FrameModel, obs: Observations, fit, method: str, target_frame_mm=DEFAULT_TARGET_FRAME_MM,
                    params: UncertaintyParams = UncertaintyParams(), best=None) -> PoseUncertainty | None:
    """The uncertainty stage: :func:`pose_uncertainty` of a fit (``fit.pose`` frame ->
    LPS, ``fit.inliers`` the centres kept of ``obs``); for a pose that is not the
    maximum-likelihood fit (``method`` other than multi-slice) widened by its offset
    from that fit (:func:`with_estimator_offset`; ``best``: that fit when the caller
    has it). ``None`` when the centres are too few or do not determine the pose."""
    try:
        u = pose_uncertainty(frame, obs, fit.pose, fit.inliers, target_frame_mm, group_by_kind=params.group_by_kind,
                             tube_effect=params.tube_effect, slice_jackknife=params.slice_jackknife)
    except ValueError:  # too few centres to measure the noise, or a singular fit
        return None
    if method != "multi-slice":
        if best is None:
            best = SOLVERS["multi-slice"].from_estimate(frame, obs.select(fit.inliers), fit.pose)
        if best:
            u = with_estimator_offset(u, best.pose)
    return u
