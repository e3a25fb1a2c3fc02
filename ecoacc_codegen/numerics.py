"""Least squares that give the same bits on every machine.

BLAS and LAPACK kernels (``@``, ``np.linalg.lstsq``, SciPy's optimisers) sum in an
order that depends on the CPU's vector width, so their results differ in the last
bits from one machine to the next; where a fit is nearly flat in some direction
(the controller model's tiny ``v`` and ``v^3 F`` terms) the difference grows to the
seventh digit. Every artefact key and every exported constant depends on those
numbers, so the fits here use only what IEEE 754 fixes bit for bit: element-wise
numpy arithmetic, :func:`math.fsum` (exact sums, rounded once) and exact rational
arithmetic (:class:`fractions.Fraction`) for the small systems.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np


def normal_equations(design: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(A^T A, A^T y)``, each entry an exactly rounded sum of element-wise products."""
    design = np.asarray(design, dtype=float)
    target = np.asarray(target, dtype=float)
    n = design.shape[1]
    gram = np.empty((n, n))
    for i in range(n):
        for j in range(i, n):
            gram[i, j] = gram[j, i] = math.fsum(design[:, i] * design[:, j])
    moment = np.array([math.fsum(design[:, i] * target) for i in range(n)])
    return gram, moment


def solve_exact(matrix: list[list[Fraction]], rhs: list[Fraction]) -> list[Fraction] | None:
    """``matrix x = rhs`` by Gauss-Jordan elimination in rationals; ``None`` if singular."""
    n = len(rhs)
    rows = [[*matrix[i], rhs[i]] for i in range(n)]
    for col in range(n):
        pivot = next((r for r in range(col, n) if rows[r][col] != 0), None)
        if pivot is None:
            return None
        rows[col], rows[pivot] = rows[pivot], rows[col]
        head = rows[col]
        for r in range(n):
            if r != col and rows[r][col] != 0:
                factor = rows[r][col] / head[col]
                rows[r] = [a - factor * b for a, b in zip(rows[r], head, strict=True)]
    return [rows[i][n] / rows[i][i] for i in range(n)]


def column_scales(design: np.ndarray) -> np.ndarray:
    """A power of two per column near its largest magnitude (scaling by it is exact)."""
    peak = np.max(np.abs(design), axis=0)
    return np.array([math.ldexp(1.0, math.frexp(float(p))[1]) if p > 0 else 1.0 for p in peak])


def lstsq_deterministic(design: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Least-squares coefficients, the same bits on every machine (see the module)."""
    scale = column_scales(design)
    gram, moment = normal_equations(design / scale, target)
    solution = solve_exact(_fractions(gram), [Fraction(float(m)) for m in moment])
    if solution is None:
        raise ValueError("least squares: the design matrix is rank deficient")
    return np.array([float(x) for x in solution]) / scale


def constrained_lstsq_deterministic(
    design: np.ndarray,
    target: np.ndarray,
    constraints: np.ndarray,
    bounds: np.ndarray,
    tolerance: float,
    max_iterations: int = 200,
) -> tuple[np.ndarray, bool]:
    """Least squares subject to ``constraints @ x >= bounds - tolerance`` (a dual active set).

    Starts from the unconstrained solution and adds the most violated constraint, solving
    each equality-constrained problem exactly; a constraint whose multiplier turns negative
    leaves the set. Returns ``(x, converged)``.
    """
    scale = column_scales(design)
    a, g = design / scale, constraints / scale
    gram, moment = normal_equations(a, target)
    hessian, gradient = _fractions(gram), [Fraction(float(m)) for m in moment]
    active: list[int] = []
    x = _equality_lstsq(hessian, gradient, g, bounds, active)
    for _ in range(max_iterations):
        assert x is not None
        slack = _rows_times(g, x) - bounds
        worst = int(np.argmin(slack))
        if slack[worst] >= -tolerance:
            return np.array([float(c) for c in x]) / scale, True
        trial = _equality_lstsq(hessian, gradient, g, bounds, [*active, worst])
        if trial is None:  # dependent on the active rows: it cannot be made active
            return np.array([float(c) for c in x]) / scale, False
        active.append(worst)
        x = trial
        x, active = _drop_negative_multipliers(hessian, gradient, g, bounds, active, x)
    return np.array([float(c) for c in x]) / scale, False


def _fractions(matrix: np.ndarray) -> list[list[Fraction]]:
    return [[Fraction(float(v)) for v in row] for row in matrix]


def _rows_times(rows: np.ndarray, x: list[Fraction]) -> np.ndarray:
    """``rows @ x`` in element-wise float arithmetic, term by term in column order."""
    out = np.zeros(rows.shape[0])
    for j, coefficient in enumerate(x):
        out = out + rows[:, j] * float(coefficient)
    return out


def _kkt_solution(
    hessian: list[list[Fraction]],
    gradient: list[Fraction],
    g: np.ndarray,
    bounds: np.ndarray,
    active: list[int],
) -> list[Fraction] | None:
    """``[x; multipliers]`` of ``min |Ax - y|^2`` with the active rows as equalities."""
    n, k = len(gradient), len(active)
    rows = [[Fraction(float(v)) for v in g[i]] for i in active]
    matrix = [[*hessian[i], *(-rows[r][i] for r in range(k))] for i in range(n)]
    matrix += [[*rows[r], *([Fraction(0)] * k)] for r in range(k)]
    rhs = [*gradient, *(Fraction(float(bounds[i])) for i in active)]
    return solve_exact(matrix, rhs)


def _equality_lstsq(hessian, gradient, g, bounds, active) -> list[Fraction] | None:
    solution = _kkt_solution(hessian, gradient, g, bounds, active)
    return None if solution is None else solution[: len(gradient)]


def _drop_negative_multipliers(hessian, gradient, g, bounds, active, x):
    """Release active rows whose multiplier is negative, most negative first."""
    n = len(gradient)
    while active:
        solution = _kkt_solution(hessian, gradient, g, bounds, active)
        assert solution is not None
        multipliers = solution[n:]
        lowest = min(range(len(active)), key=lambda r: multipliers[r])
        if multipliers[lowest] >= 0:
            return solution[:n], active
        active = [i for r, i in enumerate(active) if r != lowest]
        x = _equality_lstsq(hessian, gradient, g, bounds, active)
    return x, active
