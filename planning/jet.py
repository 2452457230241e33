"""Second-order forward-mode differentiation ("jets") for the closed-form kinematics.

A :class:`Jet` carries, for a batch of ``N`` evaluation points, a scalar value and its exact
gradient and Hessian with respect to ``n`` independent variables (here ``q = (q1, q2, q3)``,
so ``n = 3``). Every primitive below propagates derivatives with its analytic rule
(product rule, quotient rule, chain rule for ``sin``, ``cos``, ``sqrt``, ``atan2``, ...), so
gradients and Hessians of ``f`` and ``g`` (paper Eq. metric) and of the tip map ``K`` (paper
Eq. Gaussian, ``J`` and ``H_o``) are analytic, not finite differences. The tests compare them
with central finite differences.

Shapes: ``val (N,)``, ``grad (N, n)``, ``hess (N, n, n)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Union

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
Operand = Union["Jet", float, FloatArray]


@dataclass(frozen=True, slots=True)
class Jet:
    """A batch of scalars with exact first and second derivatives."""

    val: FloatArray
    grad: FloatArray
    hess: FloatArray

    @staticmethod
    def variables(x: FloatArray) -> tuple[Jet, ...]:
        """Seed independent variables from ``x`` of shape ``(N, n)``; returns ``n`` jets."""
        x = np.asarray(x, dtype=np.float64)
        n_pts, n = x.shape
        out = []
        for i in range(n):
            grad = np.zeros((n_pts, n))
            grad[:, i] = 1.0
            out.append(Jet(x[:, i].copy(), grad, np.zeros((n_pts, n, n))))
        return tuple(out)

    @staticmethod
    def constant(value: float | FloatArray, like: Jet) -> Jet:
        """A jet with zero derivatives, broadcast to the batch of ``like``."""
        val = np.broadcast_to(np.asarray(value, dtype=np.float64), like.val.shape).copy()
        return Jet(val, np.zeros_like(like.grad), np.zeros_like(like.hess))

    def _lift(self, other: Operand) -> Jet:
        return other if isinstance(other, Jet) else Jet.constant(other, self)

    def __add__(self, other: Operand) -> Jet:
        o = self._lift(other)
        return Jet(self.val + o.val, self.grad + o.grad, self.hess + o.hess)

    __radd__ = __add__

    def __neg__(self) -> Jet:
        return Jet(-self.val, -self.grad, -self.hess)

    def __sub__(self, other: Operand) -> Jet:
        return self + (-self._lift(other))

    def __rsub__(self, other: Operand) -> Jet:
        return self._lift(other) - self

    def __mul__(self, other: Operand) -> Jet:
        o = self._lift(other)
        a, b = self, o
        val = a.val * b.val
        grad = a.grad * b.val[:, None] + b.grad * a.val[:, None]
        cross = np.einsum("ni,nj->nij", a.grad, b.grad)
        hess = (
            a.hess * b.val[:, None, None]
            + b.hess * a.val[:, None, None]
            + cross
            + cross.transpose(0, 2, 1)
        )
        return Jet(val, grad, hess)

    __rmul__ = __mul__

    def _unary(self, f0: FloatArray, f1: FloatArray, f2: FloatArray) -> Jet:
        """Chain rule for ``h(x)`` given ``h(x), h'(x), h''(x)``."""
        grad = f1[:, None] * self.grad
        hess = f1[:, None, None] * self.hess + f2[:, None, None] * np.einsum(
            "ni,nj->nij", self.grad, self.grad
        )
        return Jet(f0, grad, hess)

    def reciprocal(self) -> Jet:
        """``1 / x``."""
        v = self.val
        return self._unary(1.0 / v, -1.0 / v**2, 2.0 / v**3)

    def __truediv__(self, other: Operand) -> Jet:
        return self * self._lift(other).reciprocal()

    def __rtruediv__(self, other: Operand) -> Jet:
        return self._lift(other) * self.reciprocal()

    def square(self) -> Jet:
        """``x**2``."""
        return self * self


def sin(x: Jet) -> Jet:
    """``sin(x)`` with derivatives ``cos x`` and ``-sin x``."""
    s, c = np.sin(x.val), np.cos(x.val)
    return x._unary(s, c, -s)


def cos(x: Jet) -> Jet:
    """``cos(x)`` with derivatives ``-sin x`` and ``-cos x``."""
    s, c = np.sin(x.val), np.cos(x.val)
    return x._unary(c, -s, -c)


def sqrt(x: Jet) -> Jet:
    """``sqrt(x)`` for ``x > 0``."""
    r = np.sqrt(x.val)
    return x._unary(r, 0.5 / r, -0.25 / (r * x.val))


def asin(x: Jet) -> Jet:
    """``asin(x)`` for ``|x| < 1``."""
    w = 1.0 - x.val**2
    return x._unary(np.arcsin(x.val), 1.0 / np.sqrt(w), x.val / w**1.5)


def acos(x: Jet) -> Jet:
    """``acos(x)`` for ``|x| < 1``."""
    w = 1.0 - x.val**2
    return x._unary(np.arccos(x.val), -1.0 / np.sqrt(w), -x.val / w**1.5)


def atan2(y: Jet, x: Jet) -> Jet:
    """``atan2(y, x)`` with the analytic gradient ``(x dy - y dx) / (x^2 + y^2)``.

    Second derivatives: with ``r2 = x^2 + y^2``,
    ``h_yy = -2xy/r2^2``, ``h_xx = 2xy/r2^2``, ``h_xy = (y^2 - x^2)/r2^2``.
    """
    xv, yv = x.val, y.val
    r2 = xv**2 + yv**2
    hy = xv / r2
    hx = -yv / r2
    hyy = -2.0 * xv * yv / r2**2
    hxx = 2.0 * xv * yv / r2**2
    hxy = (yv**2 - xv**2) / r2**2
    grad = hy[:, None] * y.grad + hx[:, None] * x.grad
    outer = np.einsum
    hess = (
        hy[:, None, None] * y.hess
        + hx[:, None, None] * x.hess
        + hyy[:, None, None] * outer("ni,nj->nij", y.grad, y.grad)
        + hxx[:, None, None] * outer("ni,nj->nij", x.grad, x.grad)
        + hxy[:, None, None]
        * (outer("ni,nj->nij", x.grad, y.grad) + outer("ni,nj->nij", y.grad, x.grad))
    )
    return Jet(np.arctan2(yv, xv), grad, hess)
