"""The controller the design optimises: C(s) = kp + ki/s + kd s/(1 + s T_f).

T_f = 0 is the ideal derivative of the paper (C = kp + ki/s + kd s). With a derivative filter
T_f is either tied to the gains, T_f = T_d/N = kd/(N kp) (the textbook form; Åström &
Hägglund, *Advanced PID Control*, 2006, give N = 8…20), or a fixed time constant.

For fixed (kp, kd) both are affine in ki, C(iω) = K(iω) + ki/(iω) with the ki-independent part

    K(iω) = kp + kd iω / (1 + iω T_f),

so the ki maximisation (`hil.design.pid`) takes K as its parameter: T_f = kd/(N kp) is fixed
once (kp, kd) are, and the constraint stays a convex quadratic in ki at each frequency.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hil.core.errors import DesignError

#: N of T_f = T_d/N when a filter is applied without an explicit N or T_f.
DEFAULT_N = 10.0


@dataclass(frozen=True)
class PidForm:
    """The derivative of C(s): ideal (both None), T_f = kd/(n kp), or T_f = tf.

    Attributes
    ----------
    n : float, optional
        N of T_f = T_d/N = kd/(N kp); > 0.
    tf : float, optional
        A fixed T_f in s; > 0.

    Raises
    ------
    DesignError
        Both given, or a value that is not a finite number > 0.
    """

    n: float | None = None
    tf: float | None = None

    def __post_init__(self) -> None:
        if self.n is not None and self.tf is not None:
            raise DesignError("give the derivative filter as N or as T_f, not both")
        for name, value, unit in (("derivative_n", self.n, ""),
                                  ("derivative_tf", self.tf, " s")):
            if value is None:
                continue
            if not (isinstance(value, int | float) and not isinstance(value, bool)
                    and math.isfinite(value) and value > 0):
                raise DesignError(f"{name} must be a finite number > 0{unit}, got {value!r}: a "
                                  "derivative filter needs a positive time constant")
            object.__setattr__(self, "n" if name == "derivative_n" else "tf", float(value))

    @property
    def filtered(self) -> bool:
        return self.n is not None or self.tf is not None

    def time_constant(self, kp: np.ndarray | float, kd: np.ndarray | float) -> np.ndarray:
        """T_f for the gains (0 for the ideal derivative, and where kd = 0 under T_d/N)."""
        kp, kd = np.asarray(kp, dtype=float), np.asarray(kd, dtype=float)
        if self.tf is not None:
            return np.broadcast_to(self.tf, np.broadcast(kp, kd).shape).astype(float)
        if self.n is None:
            return np.zeros(np.broadcast(kp, kd).shape)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(kd > 0, kd / (self.n * kp), 0.0)

    def fixed_part(self, kp: np.ndarray | float, kd: np.ndarray | float,
                   omega: np.ndarray) -> np.ndarray:
        """K(iω) = kp + kd iω/(1 + iω T_f), broadcast over kp, kd and ω."""
        kp, kd = np.asarray(kp, dtype=float), np.asarray(kd, dtype=float)
        w = np.asarray(omega, dtype=float)
        if not self.filtered:
            return kp + 1j * kd * w
        tf = self.time_constant(kp, kd)
        return kp + kd * (1j * w) / (1.0 + 1j * w * tf)

    def response(self, kp: float, ki: float, kd: float, omega: np.ndarray) -> np.ndarray:
        """C(iω) = K(iω) + ki/(iω)."""
        w = np.asarray(omega, dtype=float)
        if not self.filtered:
            # The ideal form as the design has always evaluated it (bit for bit).
            return kp + 1j * (kd * w - ki / w)
        return self.fixed_part(kp, kd, w) - 1j * ki / w

    def describe(self) -> str:
        if self.n is not None:
            return f"T_f = T_d/{self.n:g}"
        if self.tf is not None:
            return f"T_f = {self.tf:g} s"
        return "ideal derivative"


#: The paper's controller: no derivative filter.
IDEAL = PidForm()


def pid_response(kp: float, ki: float, kd: float, tf: float, omega: np.ndarray) -> np.ndarray:
    """C(iω) = kp + ki/(iω) + kd iω/(1 + iω T_f) for a given T_f (0: ideal derivative)."""
    return (PidForm(tf=tf) if tf > 0 else IDEAL).response(kp, ki, kd, omega)


__all__ = ["DEFAULT_N", "IDEAL", "PidForm", "pid_response"]
