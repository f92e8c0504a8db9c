"""The cubic system of any dimension n (Havens et al. 2022, §5.1).

``x' = (1 - x^T M x)(-x)``, integrated by RK4 with dt = 0.1. Trajectories stay on the ray of x0;
``s = x^T M x`` obeys ``s' = -2 s (1 - s)``, so x0 converges iff ``x0^T M x0 < 1``: the ROA is
the ellipsoid ``{x^T M x < 1}`` and the largest l2 ball inside it has ``r* = lambda_max(M)^(-1/2)``.
"""

from __future__ import annotations

import os

import numpy as np

from roa_gym.closed_loop import TorchClosedLoop
from roa_gym.errors import SpecError
from roa_gym.specs import StateSpec


def random_pd_matrix(n: int, seed: int, *, eig_low: float = 0.5, eig_high: float = 2.0) -> np.ndarray:
    """A random symmetric positive-definite n x n matrix: ``Q diag(l) Q^T``, Q Haar-orthogonal,
    eigenvalues uniform in [eig_low, eig_high]. Seeded.

    Raises:
        SpecError: n so large that its n x n matrices cannot fit in this machine's memory (checked before
            anything is allocated: n = 100000 would try to allocate 74.5 GiB per matrix).
    """
    check_dimension_fits(n)
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, n))
    Q, R = np.linalg.qr(A)
    Q = Q * np.sign(np.diag(R))
    lam = rng.uniform(eig_low, eig_high, size=n)
    M = (Q * lam) @ Q.T
    return (M + M.T) / 2


#: n x n float64 arrays alive at once while M is built (A, Q, R and the product).
_MATRICES = 4


def _available_bytes() -> int | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def check_dimension_fits(n: int) -> None:
    """Refuse, before allocating, a cubic dimension whose matrices need more memory than is available."""
    need = _MATRICES * 8 * int(n) ** 2
    have = _available_bytes()
    if have is not None and need > have:
        n_max = int((have / (_MATRICES * 8)) ** 0.5)
        raise SpecError(f"expected a cubic dimension n whose n x n matrices fit in memory, actual value: n={n} "
                        f"needs about {need / 2**30:.1f} GiB ({_MATRICES} n x n float64 arrays, "
                        f"{8 * n * n / 2**30:.1f} GiB each) and {have / 2**30:.1f} GiB is available; use n <= "
                        f"{n_max}")


def cubic_spec(n: int, *, box: float = 10.0, horizon: int = 100, delta: float = 1e-2) -> StateSpec:
    """State spec of the cubic system: equilibrium 0, admissible box [-box, box]^n."""
    return StateSpec(
        names=tuple(f"x{i}" for i in range(n)),
        units=("",) * n,
        equilibrium=(0.0,) * n,
        low=(-box,) * n,
        high=(box,) * n,
        horizon=horizon,
        delta=delta,
        divergence_bound=1e3,
        description=f"cubic system x' = (1 - x^T M x)(-x), n={n}, RK4 dt=0.1",
    )


class CubicSystem:
    """The cubic system with a fixed M.

    Args:
        M: symmetric positive-definite (n, n).
        dt: RK4 step.

    Example:
        >>> sys = CubicSystem.random(3, seed=0)
        >>> round(sys.r_star, 6) == round(float(np.linalg.eigvalsh(sys.M).max() ** -0.5), 6)
        True
    """

    def __init__(self, M: np.ndarray, dt: float = 0.1) -> None:
        M = np.asarray(M, dtype=np.float64)
        if M.ndim != 2 or M.shape[0] != M.shape[1]:
            raise ValueError(f"expected a square matrix M, actual shape: {M.shape}")
        self.M = M
        self.n = M.shape[0]
        self.dt = float(dt)

    @classmethod
    def random(cls, n: int, seed: int, **kw) -> CubicSystem:
        """The system with ``M = random_pd_matrix(n, seed)``."""
        return cls(random_pd_matrix(n, seed), **kw)

    @property
    def r_star(self) -> float:
        """True l2 ROA radius, ``lambda_max(M)^(-1/2)``."""
        return float(np.linalg.eigvalsh(self.M).max() ** -0.5)

    def step_numpy(self, x: np.ndarray) -> np.ndarray:
        """One RK4 step for a (B, n) numpy batch."""
        M, h = self.M, self.dt

        def f(y):
            return -(1.0 - np.einsum("bi,bi->b", y @ M, y))[:, None] * y

        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        return x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)

    def closed_loop(self, *, dtype=None, horizon: int = 100, delta: float = 1e-2,
                    box: float = 10.0) -> TorchClosedLoop:
        """A :class:`TorchClosedLoop` of this system (float64 unless ``dtype`` is given)."""
        import torch

        dtype = dtype or torch.float64
        Mt = torch.as_tensor(self.M, dtype=dtype)
        h = self.dt
        # below SYMV_MIN_N the product is cheap and torch's own matmul (no custom autograd Function) costs least
        quad = _sym_quadratic(Mt) if self.n >= SYMV_MIN_N else (lambda y: ((y @ Mt) * y).sum(dim=1, keepdim=True))
        spec = cubic_spec(self.n, box=box, horizon=horizon, delta=delta)
        return TorchClosedLoop(rk4_step(quad, h), spec, dtype=dtype, name=f"cubic-{self.n}")


def rk4_step(quad, h: float):
    """One RK4 step of ``x' = (1 - q(x))(-x)`` for a batch, given the quadratic form ``q`` ((B, n) -> (B, 1))."""

    def f(y):
        return -(1.0 - quad(y)) * y

    def step(x):
        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        return x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)

    return step


#: Batches up to this many rows take the thin-right-hand-side product ``(M y^T)^T`` (see _sym_product).
THIN_BATCH = 16
#: Batches up to this many rows, on a CPU matrix of at least SYMV_MIN_N rows, take BLAS's symmetric product ?symv
#: row by row (see _sym_product).
SYMV_ROWS = 3
SYMV_MIN_N = 256


def _symv(M):
    """``y -> y M`` row by row through BLAS's ``ssymv``/``dsymv`` (scipy's), for a CPU float32/float64 M; None where
    that does not apply (another device or dtype, a small M, no scipy BLAS)."""
    import torch

    if M.device.type != "cpu" or M.dtype not in (torch.float32, torch.float64) or M.shape[0] < SYMV_MIN_N:
        return None
    try:
        from scipy.linalg import blas
    except ImportError:  # pragma: no cover - scipy is a dependency
        return None
    fn = blas.ssymv if M.dtype == torch.float32 else blas.dsymv
    # M is symmetric, so its transpose is M itself, and the transpose of a C-ordered array is the Fortran-ordered
    # array BLAS takes without a copy; lower=1 of that view is the upper triangle of M: read once, half the matrix
    Mf = M.contiguous().numpy().T

    def product(y):
        rows = y.detach().to(M.dtype).contiguous().numpy()
        return torch.from_numpy(np.stack([fn(1.0, Mf, row, lower=1) for row in rows]))

    return product


def _sym_product(M):
    """``y -> y M`` for a batch y (B, n) and a symmetric M, no autograd.

    The product is memory-bound at large n: it streams M once per call. On a CPU, a batch of up to SYMV_ROWS rows
    goes row by row through BLAS's symmetric matrix-vector product, which reads one triangle of M, half the matrix
    (measured at n = 10,000 in float32, 2 threads: 8-10 ms per row, against 24 ms for torch's ``M @ y``, MKL); a few
    rows more take ``(M y^T)^T``, for which BLAS streams M about once (34 ms for 4 rows, where ``y @ M`` packs M and
    costs about 3x); many rows (finite differences: n + 1 per start) take ``y @ M``, whose result is contiguous for
    what follows (measured at n = 1000, 1001 rows: 43 ms against 73 ms).
    """
    symv = _symv(M)

    def product(y):
        b = y.shape[0]
        if symv is not None and 0 < b <= SYMV_ROWS:
            return symv(y)
        return (M @ y.T).T if 1 < b <= THIN_BATCH else y @ M

    return product


def _sym_quadratic(M):
    """``y -> (y^T M y)`` per row, shape (B, 1), for a symmetric M, whose backward streams M no more.

    The gradient of ``y^T M y`` is ``2 M y``: the forward's own product, kept. Autograd through ``(y @ M * y).sum()``
    would stream M a second time for ``(g y) M^T``; at large n, where every product is a pass over M, that halves the
    passes of an autodiff rollout (4 per RK4 step, not 8).
    """
    import torch

    product = _sym_product(M)

    class SymQuadratic(torch.autograd.Function):
        @staticmethod
        def forward(ctx, y):
            p = product(y)
            ctx.save_for_backward(p)
            return (p * y).sum(dim=1, keepdim=True)

        @staticmethod
        def backward(ctx, g):
            (p,) = ctx.saved_tensors
            return 2.0 * g * p

    return SymQuadratic.apply
