"""State specifications: what "the state", "the equilibrium" and "failure" mean for an env.

A :class:`StateSpec` is pure data plus a few pure functions on batched numpy arrays. The
attack works in *C-coordinates* ``z = C (x - x_e)`` (angles wrapped), where the candidate set
``B(r)`` is the plain p-norm ball of radius ``r``.

Example:
    >>> import numpy as np
    >>> spec = StateSpec(names=("theta", "theta_dot"), equilibrium=(0.0, 0.0), periodic=(0,),
    ...                  low=(-np.pi, -8.0), high=(np.pi, 8.0))
    >>> float(spec.loss(np.array([[2 * np.pi + 0.1, 0.0]]))[0].round(6))
    0.01
    >>> round(spec.r_max(p=2), 4)
    3.1416
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from roa_gym.builtin_specs import SPECS
from roa_gym.errors import SpecError

NORMS = (1, 2, math.inf)


def parse_norm(p: Any) -> float:
    """Return p as one of ``1, 2, inf``; accepts ``"1"``, ``"2"``, ``"inf"``, ``"linf"``."""
    if isinstance(p, str):
        key = p.strip().lower().lstrip("l")
        table = {"1": 1, "2": 2, "inf": math.inf, "infinity": math.inf}
        if key not in table:
            raise ValueError(f"expected norm p in {{1, 2, inf}}, actual value: {p!r}")
        return table[key]
    if isinstance(p, bool) or not isinstance(p, (int, float)) or p not in NORMS:
        raise ValueError(f"expected norm p in {{1, 2, inf}}, actual value: {p!r}")
    return math.inf if p == math.inf else int(p)


def norm_label(p: Any) -> str:
    """The text of a norm: ``"1"``, ``"2"`` or ``"inf"`` (p as :func:`parse_norm` accepts it)."""
    p = parse_norm(p)
    return "inf" if p == math.inf else str(int(p))


def dual_norm(p: float) -> float:
    """The dual exponent q with 1/p + 1/q = 1."""
    return {1: math.inf, 2: 2, math.inf: 1}[p]


def norm(z: np.ndarray, p: float, axis: int = -1) -> np.ndarray:
    """p-norm along ``axis`` for p in {1, 2, inf}."""
    if p == math.inf:
        return np.max(np.abs(z), axis=axis)
    if p == 1:
        return np.sum(np.abs(z), axis=axis)
    return np.sqrt(np.sum(z * z, axis=axis))


def log_unit_ball_volume(n: int, p: Any) -> float:
    """``log V_p(n)``, the log-volume of the unit p-ball in R^n (p in {1, 2, inf}):
    ``n log(2 Gamma(1 + 1/p)) - log Gamma(1 + n/p)``; ``n log 2`` for p = inf."""
    p = parse_norm(p)
    if p == math.inf:
        return n * math.log(2.0)
    return n * math.log(2.0 * math.gamma(1.0 + 1.0 / p)) - math.lgamma(1.0 + n / p)


def _percent(frac: float) -> str:
    """A fraction as a percentage with 2 significant digits (tiny ones in powers of ten)."""
    if frac >= 1e-6:
        return f"{100 * frac:.2g}%"
    if frac <= 0:
        return "0%"
    return f"{100 * frac:.1e}%"


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Wrap angles into (-pi, pi]."""
    w = np.mod(a + np.pi, 2 * np.pi) - np.pi
    return np.where(w == -np.pi, np.pi, w)


#: The longest horizon T a spec, a task file, a suite or ``--horizon`` may ask for: 200 times the longest of the
#: shipped tasks (500). A rollout costs T steps per state, so ``--horizon 1e9`` sat at its first level for hours.
MAX_HORIZON = 100_000


def check_int(v: Any, name: str, lo: int, hi: int | None = None) -> int:
    """An integer setting in ``[lo, hi]`` (``7.0`` reads as 7), or a one-line :class:`SpecError`: ``7.9``,
    ``true``, ``"7"``, NaN and values out of range are refused, not rounded."""
    ok = not isinstance(v, bool) and isinstance(v, (int, np.integer, float, np.floating))
    f = float(v) if ok else math.nan
    if not (math.isfinite(f) and f == int(f) and f >= lo):
        raise SpecError(f"expected {name} >= {lo} (an integer), actual value: {v!r}")
    if hi is not None and f > hi:
        why = " (a cost guard: each rollout takes T steps)" if name.startswith("horizon") else ""
        raise SpecError(f"expected {name} <= {hi}{why}, actual value: {v!r}")
    return int(f)


def _check_number(v: Any, name: str) -> float:
    """A finite number > 0 (not a bool), or a one-line :class:`SpecError`."""
    ok = not isinstance(v, bool) and isinstance(v, (int, np.integer, float, np.floating))
    f = float(v) if ok else math.nan
    if not (math.isfinite(f) and f > 0):
        raise SpecError(f"expected {name} > 0 (a finite number), actual value: {v!r}")
    return f


def _as_tuple(x: Any, name: str, n: int | None = None) -> tuple[float, ...]:
    arr = np.asarray(x, dtype=float).reshape(-1)
    if n is not None and arr.shape[0] != n:
        raise SpecError(f"expected {name} of length {n}, actual length: {arr.shape[0]} ({x!r})")
    return tuple(float(v) for v in arr)


@dataclass(frozen=True)
class StateSpec:
    """Coordinates, equilibrium and failure semantics of a closed loop's state.

    Args:
        names: one name per state coordinate.
        equilibrium: the equilibrium x_e.
        periodic: indices of angle coordinates (period 2 pi); differences to x_e are wrapped.
        low, high: the admissible box (absolute coordinates); ``r_max`` is the largest ball in it.
        scale: diagonal of the default C (``None``: identity).
        horizon: default horizon T.
        delta: default failure threshold on ``L_T = ||d(x_T, x_e)||^2``.
        termination_is_failure: an episode that terminates before T is a failure (CartPole).
        divergence_bound: a state with ``max |d(x, x_e)| >`` this bound has diverged.
        slice_axes: the two coordinates of the default 2-D ground-truth slice.
        tail_from: if set, the loss is ``max_{t in [tail_from, T]} ||d(x_t, x_e)||^2`` (tail loss).
        description: free text.
        units: one physical unit per coordinate (``"rad"``, ``"m/s"``; ``""`` = unitless), or None (not stated:
            :meth:`unit` derives rad and rad/s for angles and their rates).
    """

    names: tuple[str, ...]
    equilibrium: tuple[float, ...]
    periodic: tuple[int, ...] = ()
    low: tuple[float, ...] | None = None
    high: tuple[float, ...] | None = None
    scale: tuple[float, ...] | None = None
    horizon: int = 100
    delta: float = 1e-2
    termination_is_failure: bool = False
    divergence_bound: float = 1e3
    slice_axes: tuple[int, int] = (0, 1)
    tail_from: int | None = None
    description: str = ""
    units: tuple[str, ...] | None = None
    _cache: dict = field(default_factory=dict, repr=False, compare=False, hash=False)

    def __post_init__(self) -> None:
        if isinstance(self.names, str) or not all(isinstance(s, str) for s in self.names):
            raise SpecError(f"expected names as a list of strings, one per coordinate, actual value: {self.names!r}")
        names = tuple(self.names)
        n = len(names)
        if n == 0:
            raise SpecError("expected at least one state coordinate, actual value: names=()")
        set_ = object.__setattr__
        set_(self, "names", names)
        set_(self, "equilibrium", _as_tuple(self.equilibrium, "equilibrium", n))
        if isinstance(self.periodic, (str, bytes)):
            raise SpecError(f"expected periodic as a list of coordinate indices, actual value: {self.periodic!r}")
        try:
            periodic = tuple(check_int(i, "periodic index", 0, n - 1) for i in self.periodic)
        except SpecError:
            raise SpecError(f"expected periodic indices in [0, {n}) (integers), actual value: "
                            f"{list(self.periodic)!r}") from None
        set_(self, "periodic", periodic)
        low = _as_tuple(self.low, "low", n) if self.low is not None else (-math.inf,) * n
        high = _as_tuple(self.high, "high", n) if self.high is not None else (math.inf,) * n
        xe = self.equilibrium
        if any(not (lo < e < hi) for lo, e, hi in zip(low, xe, high)):
            raise SpecError(
                f"expected low < equilibrium < high, actual value: low={low}, equilibrium={xe}, high={high}"
            )
        wide = [i for i, (lo, hi) in enumerate(zip(low, high)) if math.isfinite(lo) and math.isfinite(hi)
                and not math.isfinite(hi - lo)]
        if wide:
            i = wide[0]
            raise SpecError(f"expected a box whose width high - low is a finite number, actual value: {names[i]} in "
                            f"[{low[i]:g}, {high[i]:g}] (the width overflows); give a smaller box, or 'inf' for an "
                            f"unbounded coordinate")
        set_(self, "low", low)
        set_(self, "high", high)
        if self.scale is not None:
            scale = _as_tuple(self.scale, "scale", n)
            if any(not (s > 0 and math.isfinite(s)) for s in scale):
                raise SpecError(f"expected positive finite scale, actual value: {scale!r}")
            set_(self, "scale", scale)
        set_(self, "horizon", check_int(self.horizon, "horizon T", 1, MAX_HORIZON))
        set_(self, "delta", _check_number(self.delta, "delta"))
        if isinstance(self.divergence_bound, bool) or not float(self.divergence_bound) > 0:
            raise SpecError(f"expected divergence_bound > 0, actual value: {self.divergence_bound!r}")
        set_(self, "divergence_bound", float(self.divergence_bound))
        if not isinstance(self.termination_is_failure, (bool, np.bool_)):
            raise SpecError(f"expected termination_is_failure true or false, actual value: "
                            f"{self.termination_is_failure!r}")
        axes = tuple(check_int(a, "slice axis", 0) for a in self.slice_axes)
        if len(axes) != 2 or axes[0] == axes[1] or not all(0 <= a < n for a in axes):
            if n == 1:
                axes = (0, 0)
            else:
                raise SpecError(f"expected two distinct slice axes in [0, {n}), actual value: {axes!r}")
        set_(self, "slice_axes", axes)
        if self.tail_from is not None:
            set_(self, "tail_from", check_int(self.tail_from, "tail_from", 1, MAX_HORIZON))
        if self.units is not None:
            units = self.units
            if isinstance(units, str) or len(tuple(units)) != n or not all(isinstance(u, str) for u in units):
                raise SpecError(f"expected units as a list of {n} strings, one per coordinate ({', '.join(names)}; "
                                f"\"\" for a unitless one), actual value: {units!r}")
            set_(self, "units", tuple(u.strip() for u in units))

    # ---- basic properties -------------------------------------------------------------------
    @property
    def n(self) -> int:
        """State dimension."""
        return len(self.names)

    @property
    def xe(self) -> np.ndarray:
        """The equilibrium as a float64 array."""
        return np.asarray(self.equilibrium, dtype=np.float64)

    def default_C(self) -> np.ndarray:
        """The default scaling C = diag(scale) (identity where no scale is given)."""
        if self.scale is None:
            return np.eye(self.n)
        return np.diag(np.asarray(self.scale, dtype=np.float64))

    def replace(self, **changes: Any) -> StateSpec:
        """A copy with some fields changed (validated again)."""
        changes.pop("_cache", None)
        return dataclasses.replace(self, **changes)

    # ---- geometry ---------------------------------------------------------------------------
    def diff(self, x: np.ndarray) -> np.ndarray:
        """``d(x, x_e)``: x - x_e with periodic coordinates wrapped into (-pi, pi]. Batched."""
        d = np.asarray(x, dtype=np.float64) - self.xe
        if self.periodic:
            d = d.copy()
            idx = list(self.periodic)
            d[..., idx] = wrap_angle(d[..., idx])
        return d

    def loss(self, x: np.ndarray) -> np.ndarray:
        """``||d(x, x_e)||_2^2`` for a batch of states, shape (..., n) -> (...)."""
        d = self.diff(x)
        return np.sum(d * d, axis=-1)

    def validate_state(self, x0: Any, *, batch: bool = False) -> np.ndarray:
        """Return x0 as float64, raising a clear ValueError for a wrong length or non-finite values."""
        arr = np.asarray(x0, dtype=np.float64)
        if batch:
            if arr.ndim != 2 or arr.shape[1] != self.n:
                raise ValueError(
                    f"expected a batch of states of shape (B, {self.n}) for coordinates {self.names}, "
                    f"actual shape: {arr.shape}"
                )
        elif arr.shape != (self.n,):
            raise ValueError(
                f"expected a state of length {self.n} ({', '.join(self.names)}), actual shape: {arr.shape}"
            )
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"expected a finite initial state, actual value: {arr.tolist()!r}")
        return arr

    def check_C(self, C: Any | None) -> np.ndarray:
        """Validate a scaling matrix C (n x n, invertible) or a diagonal given as a vector."""
        if C is None:
            return self.default_C()
        Cm = np.asarray(C, dtype=np.float64)
        if Cm.ndim == 1:
            Cm = np.diag(Cm)
        if Cm.shape != (self.n, self.n):
            raise ValueError(
                f"expected C of shape ({self.n}, {self.n}) or a diagonal of length {self.n}, "
                f"actual shape: {np.asarray(C).shape}"
            )
        if not np.all(np.isfinite(Cm)):
            raise ValueError("expected a finite C, actual value contains inf or nan")
        d = self._diagonal(Cm)  # a diagonal C (the default): its condition number without an SVD of n x n
        cond = float(d.max() / d.min()) if d is not None else np.linalg.cond(Cm)
        if not math.isfinite(cond) or cond > 1e12:
            raise ValueError(f"expected an invertible C, actual condition number: {cond:.3g}; pass a non-singular C")
        return Cm

    def r_max(self, C: Any | None = None, p: Any = 2) -> float:
        """Largest r such that ``{x : ||C (x - x_e)||_p <= r}`` lies in the admissible box.

        For ``x - x_e = C^-1 z`` with ``||z||_p <= r``, coordinate i reaches at most
        ``r * ||row_i(C^-1)||_q`` (q the dual of p), so ``r_max = min_i h_i / ||row_i(C^-1)||_q``
        with ``h_i`` the distance from x_e to the nearer box face. Periodic coordinates are also
        capped at pi (beyond it the wrapped distance decreases again).
        """
        p = parse_norm(p)
        Cm = self.check_C(C)
        d = self._diagonal(Cm)
        xe = self.xe
        h = np.minimum(xe - np.asarray(self.low), np.asarray(self.high) - xe)
        for i in self.periodic:
            h[i] = min(h[i], math.pi)
        # row i of C^-1 is e_i / d_i for a diagonal C (no n x n inverse): its norm 1 / |d_i| in every norm
        rows = 1.0 / d if d is not None else norm(np.linalg.inv(Cm), dual_norm(p), axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            caps = np.where(rows > 0, h / rows, np.inf)
        r = float(np.min(caps))
        return r

    # ---- physical units -------------------------------------------------------------------------
    def unit(self, i: int) -> str | None:
        """The unit of coordinate ``i``: the spec's ``units`` entry ("" = unitless), else derived (a periodic
        coordinate is an angle, rad; ``<angle>_dot`` its rate, rad/s), else None (not stated)."""
        if self.units is not None:
            return self.units[i]
        name = self.names[i]
        if i in self.periodic:
            return "rad"
        if name.endswith("_dot") and name[:-4] in self.names and self.names.index(name[:-4]) in self.periodic:
            return "rad/s"
        return None

    def ball_extent(self, r: float, C: Any | None = None, p: Any = 2) -> np.ndarray:
        """How far the ball ``{x : ||C (x - x_e)||_p <= r}`` reaches along each coordinate, in the state's own units:
        ``r ||row_i(C^-1)||_q`` (q the dual of p), which is ``r / C_ii`` for a diagonal C, in every norm. With
        p = inf every coordinate reaches its extent at once (the ball is a box); with p = 1, 2 each alone."""
        p = parse_norm(p)
        d = self._diagonal(C)
        if d is not None:
            return float(r) / d
        Cinv = np.linalg.inv(self.check_C(C))
        return float(r) * norm(Cinv, dual_norm(p), axis=1)

    def _diagonal(self, C: Any | None) -> np.ndarray | None:
        """|diag(C)| for the spec's C, a diagonal given as a vector or a diagonal matrix (positive, finite); None for
        any other C (a large diagonal C then costs no n x n work)."""
        if C is None:
            return np.ones(self.n) if self.scale is None else np.asarray(self.scale, dtype=np.float64)
        Cm = np.asarray(C, dtype=np.float64)
        d = Cm if Cm.ndim == 1 else (np.diag(Cm) if Cm.ndim == 2 and Cm.shape == (self.n, self.n) else None)
        if d is None or d.shape != (self.n,):
            return None
        d = np.abs(d)
        if not (np.all(np.isfinite(d)) and np.all(d > 0)):
            return None
        # every diagonal entry is non-zero: C is diagonal iff it has no other non-zero entry (no n x n temporaries)
        return d if Cm.ndim == 1 or np.count_nonzero(Cm) == self.n else None

    def ball_box_fraction(self, r: float, C: Any | None = None, p: Any = 2) -> tuple[float, str]:
        """The fraction of the admissible box's volume that the ball ``{x : ||C (x - x_e)||_p <= r}`` covers.

        Returns ``(fraction, how)``: ``how`` is ``"inside"`` (the ball lies in the box: ``V_p(n) r^n / |det C|``
        over the box's volume, exact), ``"covers"`` (every corner of the box is in the ball: 1), ``"partial"`` (the
        ball crosses the box's faces: the fraction of 200,000 uniform points of the box inside it, seeded; fewer
        for n > 100) or
        ``"unbounded"`` (the box is infinite: nan).
        """
        frac, how, _ = self._box_fraction(r, C, p)
        return frac, how

    def _box_fraction(self, r: float, C: Any | None, p: Any) -> tuple[float, str, float]:
        """:meth:`ball_box_fraction` and the natural log of the fraction (nan where not computed exactly)."""
        p = parse_norm(p)
        d = self._diagonal(C)
        Cm = np.diag(d) if d is not None and self.n <= 64 else (None if d is not None else self.check_C(C))
        lo, hi = np.asarray(self.low, dtype=float), np.asarray(self.high, dtype=float)
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            return math.nan, "unbounded", math.nan
        r = float(r)
        if r <= 0:
            return 0.0, "inside", -math.inf
        xe = self.xe
        if d is not None:
            h = np.minimum(xe - lo, hi - xe)
            for i in self.periodic:
                h[i] = min(h[i], math.pi)
            r_in, logdet = float(np.min(h * d)), float(np.sum(np.log(d)))
        else:
            r_in, logdet = self.r_max(Cm, p), float(np.linalg.slogdet(Cm)[1])
        if r <= r_in * (1 + 1e-12):
            n = self.n
            log_frac = log_unit_ball_volume(n, p) + n * math.log(r) - logdet - float(np.sum(np.log(hi - lo)))
            return float(math.exp(min(log_frac, 0.0))), "inside", log_frac
        far = np.maximum(np.abs(lo - xe), np.abs(hi - xe))
        if d is not None:
            corner = float(norm(d * far, p))
        elif self.n <= 16:
            signs = np.array(np.meshgrid(*[[0, 1]] * self.n, indexing="ij")).reshape(self.n, -1).T
            corners = np.where(signs == 1, hi, lo) - xe
            corner = float(np.max(norm(corners @ Cm.T, p)))
        else:
            corner = math.inf
        if corner <= r:
            return 1.0, "covers", 0.0
        rng = np.random.default_rng(0)
        x = rng.uniform(lo, hi, size=(max(2000, min(200_000, 20_000_000 // self.n)), self.n))
        z = self.diff(x) * d if d is not None else self.diff(x) @ Cm.T
        return float(np.mean(norm(z, p) <= r)), "partial", math.nan

    def describe_ball(self, r: float, C: Any | None = None, p: Any = 2, *, digits: int = 3,
                      compact: bool = False) -> str:
        """The ball ``{x : ||C (x - x_e)||_p <= r}`` in physical units, one line: each coordinate's reach from x_e
        with its unit, and the fraction of the box's volume it covers, e.g. ``theta +-0.351 rad, theta_dot +-2.81
        rad/s (each alone; l2 ball); 3.1% of the box's volume``. ``compact``: ``theta 0.351 rad, theta_dot 2.81
        rad/s; 3.1% of box`` (a table cell). Radius 0: ``x_e only``."""
        if not r > 0:
            return "x_e only (radius 0)"
        p = parse_norm(p)
        ext = self.ball_extent(r, C, p)
        pm = "" if compact else "+-"
        parts = []
        units = [self.unit(i) or "" for i in range(self.n)]
        if self.n > 8:  # a summary, not n entries
            lo, hi = int(np.argmin(ext)), int(np.argmax(ext))
            same = len(set(units)) == 1 and np.allclose(ext, ext[0], rtol=1e-9)
            u = f" {units[0]}" if units[0] and len(set(units)) == 1 else ""
            parts.append(f"every coordinate ({self.names[0]} .. {self.names[-1]}) {pm}{ext[0]:.{digits}g}{u}" if same
                         else f"{self.names[lo]} {pm}{ext[lo]:.{digits}g}{(' ' + units[lo]) if units[lo] else ''} .. "
                              f"{self.names[hi]} {pm}{ext[hi]:.{digits}g}{(' ' + units[hi]) if units[hi] else ''} "
                              f"(least .. most of {self.n} coordinates)")
        for i, (name, e) in enumerate(zip(self.names, ext) if self.n <= 8 else ()):
            parts.append(f"{name} {pm}{e:.{digits}g}" + (f" {units[i]}" if units[i] else ""))
        how = "at once, a box" if p == math.inf else "each alone"
        text = ", ".join(parts) + ("" if compact else f" ({how}; l{norm_label(p)} ball)")
        frac, kind, log_frac = self._box_fraction(r, C, p)
        box = "box" if compact else "the box's volume"
        if kind == "covers":
            return text + "; covers the box"
        if kind == "unbounded":
            return text + ("; box unbounded" if compact else "; the box is unbounded (no volume fraction)")
        approx = ("~" if compact else "about ") if kind == "partial" else ""
        pct = _percent(frac)
        if kind == "inside" and frac < 1e-300:  # underflows as a float: the power of ten from the log
            pct = f"10^{log_frac / math.log(10) + 2:.0f}%"
        return text + f"; {approx}{pct} of {box}"


# ---- registry -------------------------------------------------------------------------------
_REGISTRY: dict[str, StateSpec] = {}


def register_spec(name: str, spec: StateSpec, *, overwrite: bool = False) -> None:
    """Register a spec under ``name`` (usually an env id)."""
    if name in _REGISTRY and not overwrite:
        raise SpecError(f"a state spec named {name!r} is already registered; pass overwrite=True")
    _REGISTRY[name] = spec


def get_spec(name: str) -> StateSpec:
    """The registered spec for ``name``; the error lists the known names."""
    _ensure_builtin()
    if name not in _REGISTRY:
        known = ", ".join(sorted(_REGISTRY))
        raise SpecError(f"no state spec registered for {name!r}; known: {known}. Register one with "
                        f"roa_gym.specs.register_spec or give [spec] in the task file")
    return _REGISTRY[name]


def registered_specs() -> dict[str, StateSpec]:
    """A copy of the registry."""
    _ensure_builtin()
    return dict(_REGISTRY)


#: The keys a spec table (a task file's ``[spec]``, :func:`spec_from_dict`) may hold: the StateSpec fields.
SPEC_KEYS = {f.name for f in dataclasses.fields(StateSpec) if not f.name.startswith("_")}


def spec_from_dict(d: Mapping[str, Any], base: StateSpec | None = None) -> StateSpec:
    """Build a spec from a mapping (a task file's ``[spec]`` table), optionally overriding ``base``.

    Unknown keys raise a :class:`SpecError` naming the valid ones.
    """
    unknown = set(d) - SPEC_KEYS
    if unknown:
        raise SpecError(f"unknown spec keys {sorted(unknown)}; valid keys: {sorted(SPEC_KEYS)}")
    kw: dict[str, Any] = {}
    for k, v in d.items():
        if k in ("low", "high", "scale", "equilibrium") and v is not None:
            if isinstance(v, (str, bytes)) or not isinstance(v, (list, tuple)):
                raise SpecError(f"expected [spec] {k} as a list of numbers, one per coordinate, actual value: {v!r}")
            try:
                v = [_parse_float(e) for e in v]
            except (TypeError, ValueError):
                raise SpecError(f"expected [spec] {k} as a list of numbers ('inf', 'pi' allowed), actual value: "
                                f"{v!r}") from None
        kw[k] = tuple(v) if isinstance(v, list) else v
    if base is None:
        return StateSpec(**kw)
    return base.replace(**kw)


def spec_to_dict(spec: StateSpec) -> dict[str, Any]:
    """A JSON-friendly dict of the spec (infinities as strings)."""
    out: dict[str, Any] = {}
    for k in sorted(SPEC_KEYS):
        v = getattr(spec, k)
        if isinstance(v, tuple):
            v = [_jsonable_float(e) for e in v]
        out[k] = v
    return out


def _parse_float(v: Any) -> float:
    if isinstance(v, str):
        s = v.strip().lower()
        if s in ("inf", "+inf", "infinity"):
            return math.inf
        if s in ("-inf", "-infinity"):
            return -math.inf
        if s in ("pi",):
            return math.pi
        if s in ("-pi",):
            return -math.pi
    if isinstance(v, bool):
        raise ValueError(f"expected a number, actual value: {v!r}")
    return float(v)


def _jsonable_float(v: Any) -> Any:
    if isinstance(v, float) and math.isinf(v):
        return "inf" if v > 0 else "-inf"
    return v


_BUILTIN_LOADED = False


def _ensure_builtin() -> None:
    global _BUILTIN_LOADED
    if not _BUILTIN_LOADED:
        _BUILTIN_LOADED = True
        for env_id, kw in SPECS.items():
            if env_id not in _REGISTRY:
                _REGISTRY[env_id] = StateSpec(**kw)
