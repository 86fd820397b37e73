"""Camera models of DSO's ``camera.txt``, its reader/writer, and the rectifying undistorter.

Every model maps *normalised undistorted* coordinates ``(x, y) = (X/Z, Y/Z)`` to normalised
distorted ones ``(x_d, y_d)``; pixels follow as ``u = fx·x_d + cx``, ``v = fy·y_d + cy``.

Convention: DSO's pixel convention — pixel (0, 0) is the point sample at integer coordinate
(0, 0). Relative intrinsics in camera.txt (``cx < 1 and cy < 1``) are converted with
``fx·w, fy·h, cx·w − 0.5, cy·h − 0.5``.

Inverse maps (``undistort_normalized``) use Newton iterations (a closed form for FOV); they
exist for round-trip tests and for computing the rectified output camera, not for hot paths.
The undistorter builds its ``cv2.remap`` maps once; per frame it only calls ``cv2.remap``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import cv2
import numpy as np

from flownorm_vo.errors import InputError

FloatArray = np.ndarray
OUTPUT_MODES = ("crop", "full", "none", "pinhole")


# --------------------------------------------------------------------------------------------
# camera models
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CameraModel:
    """Base camera: absolute pixel intrinsics ``fx fy cx cy`` plus model coefficients.

    Subclasses implement ``distort_normalized`` and ``undistort_normalized``.
    """

    fx: float
    fy: float
    cx: float
    cy: float

    name: ClassVar[str] = "Pinhole"
    n_coefficients: ClassVar[int] = 0

    @property
    def K(self) -> FloatArray:
        """(3, 3) float64 pinhole matrix of the intrinsics (distortion not included)."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    @property
    def coefficients(self) -> tuple[float, ...]:
        """Distortion coefficients in camera.txt order (empty for pinhole)."""
        return ()

    def distort_normalized(self, x: FloatArray, y: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Normalised undistorted (x, y) (any equal shapes) → normalised distorted (x_d, y_d)."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        return x.copy(), y.copy()

    def undistort_normalized(
        self, xd: FloatArray, yd: FloatArray, iterations: int = 30
    ) -> tuple[FloatArray, FloatArray]:
        """Inverse of ``distort_normalized``; NaN where no inverse exists (beyond 90°)."""
        xd = np.asarray(xd, dtype=np.float64)
        yd = np.asarray(yd, dtype=np.float64)
        return xd.copy(), yd.copy()

    def to_pixels(self, x: FloatArray, y: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Normalised undistorted (x, y) → distorted pixel (u, v) of the input image."""
        xd, yd = self.distort_normalized(x, y)
        return self.fx * xd + self.cx, self.fy * yd + self.cy

    def from_pixels(self, u: FloatArray, v: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Distorted pixel (u, v) → normalised undistorted (x, y) (inverse of ``to_pixels``)."""
        u = np.asarray(u, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64)
        return self.undistort_normalized((u - self.cx) / self.fx, (v - self.cy) / self.fy)


@dataclass(frozen=True)
class PinholeModel(CameraModel):
    """No distortion."""

    name: ClassVar[str] = "Pinhole"


@dataclass(frozen=True)
class RadTanModel(CameraModel):
    """Radial-tangential (OpenCV ``k1 k2 p1 p2``; DSO names them ``k1 k2 r1 r2``).

    ``x_d = x(1+k1ρ²+k2ρ⁴) + 2·r1·xy + r2(ρ²+2x²)``,
    ``y_d = y(1+k1ρ²+k2ρ⁴) + 2·r2·xy + r1(ρ²+2y²)``.
    """

    k1: float = 0.0
    k2: float = 0.0
    r1: float = 0.0
    r2: float = 0.0

    name: ClassVar[str] = "RadTan"
    n_coefficients: ClassVar[int] = 4

    @property
    def coefficients(self) -> tuple[float, ...]:
        return (self.k1, self.k2, self.r1, self.r2)

    def distort_normalized(self, x: FloatArray, y: FloatArray) -> tuple[FloatArray, FloatArray]:
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        rho2 = x * x + y * y
        radial = 1.0 + self.k1 * rho2 + self.k2 * rho2 * rho2
        xd = x * radial + 2.0 * self.r1 * x * y + self.r2 * (rho2 + 2.0 * x * x)
        yd = y * radial + 2.0 * self.r2 * x * y + self.r1 * (rho2 + 2.0 * y * y)
        return xd, yd

    def jacobian(self, x: FloatArray, y: FloatArray) -> tuple[FloatArray, ...]:
        """Partial derivatives (∂x_d/∂x, ∂x_d/∂y, ∂y_d/∂x, ∂y_d/∂y) of the distortion."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        rho2 = x * x + y * y
        radial = 1.0 + self.k1 * rho2 + self.k2 * rho2 * rho2
        dradial = 2.0 * (self.k1 + 2.0 * self.k2 * rho2)  # ∂radial/∂x = dradial·x
        dxx = radial + dradial * x * x + 2.0 * self.r1 * y + 6.0 * self.r2 * x
        dxy = dradial * x * y + 2.0 * self.r1 * x + 2.0 * self.r2 * y
        dyx = dradial * x * y + 2.0 * self.r2 * y + 2.0 * self.r1 * x
        dyy = radial + dradial * y * y + 2.0 * self.r2 * x + 6.0 * self.r1 * y
        return dxx, dxy, dyx, dyy

    def undistort_normalized(
        self, xd: FloatArray, yd: FloatArray, iterations: int = 30
    ) -> tuple[FloatArray, FloatArray]:
        xd = np.asarray(xd, dtype=np.float64)
        yd = np.asarray(yd, dtype=np.float64)
        x, y = xd.copy(), yd.copy()
        for _ in range(iterations):
            fx_, fy_ = self.distort_normalized(x, y)
            ex, ey = fx_ - xd, fy_ - yd
            a, b, c, d = self.jacobian(x, y)
            det = a * d - b * c
            with np.errstate(divide="ignore", invalid="ignore"):
                x = x - (d * ex - b * ey) / det
                y = y - (-c * ex + a * ey) / det
        ex, ey = self.distort_normalized(x, y)
        bad = ~(np.abs(ex - xd) + np.abs(ey - yd) < 1e-9 * (1.0 + np.abs(xd) + np.abs(yd)))
        x = np.where(bad, np.nan, x)
        y = np.where(bad, np.nan, y)
        return x, y


@dataclass(frozen=True)
class FovModel(CameraModel):
    """FOV / ATAN model (Devernay–Faugeras) with field-of-view parameter ω (radians).

    ``r_d = atan(2·r·tan(ω/2)) / ω``; scale ``r_d / r`` (1 where r = 0 or ω = 0).
    """

    omega: float = 0.0

    name: ClassVar[str] = "FOV"
    n_coefficients: ClassVar[int] = 1

    @property
    def coefficients(self) -> tuple[float, ...]:
        return (self.omega,)

    def distort_normalized(self, x: FloatArray, y: FloatArray) -> tuple[FloatArray, FloatArray]:
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        if self.omega == 0.0:
            return x.copy(), y.copy()
        r = np.sqrt(x * x + y * y)
        with np.errstate(divide="ignore", invalid="ignore"):
            factor = np.arctan(r * 2.0 * math.tan(self.omega / 2.0)) / (self.omega * r)
        factor = np.where(r > 1e-12, factor, 1.0)
        return factor * x, factor * y

    def undistort_normalized(
        self, xd: FloatArray, yd: FloatArray, iterations: int = 30
    ) -> tuple[FloatArray, FloatArray]:
        xd = np.asarray(xd, dtype=np.float64)
        yd = np.asarray(yd, dtype=np.float64)
        if self.omega == 0.0:
            return xd.copy(), yd.copy()
        rd = np.sqrt(xd * xd + yd * yd)
        angle = rd * self.omega
        with np.errstate(divide="ignore", invalid="ignore"):
            # closed form: r = tan(r_d·ω) / (2·tan(ω/2)); no inverse beyond 90°
            r = np.tan(angle) / (2.0 * math.tan(self.omega / 2.0))
            scale0 = self.omega / (2.0 * math.tan(self.omega / 2.0))
            scale = np.where(rd > 1e-12, r / rd, scale0)
        scale = np.where(angle < math.pi / 2.0, scale, np.nan)
        return scale * xd, scale * yd


@dataclass(frozen=True)
class _ThetaPolynomialModel(CameraModel):
    """Shared maths of the fisheye models: θ = atan(r), r_d = θ(1 + c1θ² + c2θ⁴ + c3θ⁶ + c4θ⁸)."""

    c1: float = 0.0
    c2: float = 0.0
    c3: float = 0.0
    c4: float = 0.0

    n_coefficients: ClassVar[int] = 4
    small_r: ClassVar[float] = 1e-8

    @property
    def coefficients(self) -> tuple[float, ...]:
        return (self.c1, self.c2, self.c3, self.c4)

    def _theta_d(self, theta: FloatArray) -> FloatArray:
        t2 = theta * theta
        return theta * (1.0 + t2 * (self.c1 + t2 * (self.c2 + t2 * (self.c3 + t2 * self.c4))))

    def _dtheta_d(self, theta: FloatArray) -> FloatArray:
        t2 = theta * theta
        return 1.0 + t2 * (3 * self.c1 + t2 * (5 * self.c2 + t2 * (7 * self.c3 + t2 * 9 * self.c4)))

    def distort_normalized(self, x: FloatArray, y: FloatArray) -> tuple[FloatArray, FloatArray]:
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        r = np.sqrt(x * x + y * y)
        theta = np.arctan2(r, 1.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = np.where(r > self.small_r, self._theta_d(theta) / r, 1.0)
        return scale * x, scale * y

    def undistort_normalized(
        self, xd: FloatArray, yd: FloatArray, iterations: int = 30
    ) -> tuple[FloatArray, FloatArray]:
        xd = np.asarray(xd, dtype=np.float64)
        yd = np.asarray(yd, dtype=np.float64)
        rd = np.sqrt(xd * xd + yd * yd)
        theta = np.minimum(rd, 1.5)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            for _ in range(iterations):  # Newton on θ_d(θ) = r_d
                theta = theta - (self._theta_d(theta) - rd) / self._dtheta_d(theta)
            ok = (
                (np.abs(self._theta_d(theta) - rd) < 1e-10 * (1.0 + rd))
                & (theta >= 0.0)
                & (theta < math.pi / 2.0)
            )
            scale = np.where(rd > self.small_r, np.tan(theta) / rd, 1.0)
        scale = np.where(ok | (rd <= self.small_r), scale, np.nan)
        return scale * xd, scale * yd


@dataclass(frozen=True)
class KannalaBrandtModel(_ThetaPolynomialModel):
    """Kannala–Brandt: ``θ = atan2(r, 1)``, ``r_d = θ + k0θ³ + k1θ⁵ + k2θ⁷ + k3θ⁹``.

    camera.txt order ``k0 k1 k2 k3`` (= ``c1..c4``); identity where r < 1e-6 as in DSO.
    Mathematically the same polynomial as EquiDistant; kept separate because DSO's files name
    them separately.
    """

    name: ClassVar[str] = "KannalaBrandt"
    small_r: ClassVar[float] = 1e-6


@dataclass(frozen=True)
class EquiDistantModel(_ThetaPolynomialModel):
    """Equidistant fisheye (OpenCV ``cv2.fisheye``): ``θ_d = θ(1 + k1θ² + k2θ⁴ + k3θ⁶ + k4θ⁸)``.

    camera.txt order ``k1 k2 k3 k4`` (= ``c1..c4``); scale ``θ_d / r`` with θ = atan(r).
    """

    name: ClassVar[str] = "EquiDistant"


MODEL_CLASSES: dict[str, type[CameraModel]] = {
    "pinhole": PinholeModel,
    "radtan": RadTanModel,
    "fov": FovModel,
    "kannalabrandt": KannalaBrandtModel,
    "equidistant": EquiDistantModel,
}


def make_model(name: str, fx: float, fy: float, cx: float, cy: float,
               coefficients: tuple[float, ...] | list[float] = ()) -> CameraModel:
    """Build a camera model from its (case-insensitive) name and absolute pixel intrinsics.

    Names: ``pinhole``, ``radtan``, ``fov`` (alias ``atan``), ``kannalabrandt`` (alias
    ``kannala_brandt``, ``kb``), ``equidistant`` (alias ``fisheye``). Raises ValueError.
    """
    key = name.lower().replace("_", "").replace("-", "")
    key = {"atan": "fov", "kb": "kannalabrandt", "fisheye": "equidistant"}.get(key, key)
    if key not in MODEL_CLASSES:
        raise ValueError(f"unknown camera model {name!r} (known: {', '.join(MODEL_CLASSES)})")
    cls = MODEL_CLASSES[key]
    coefficients = tuple(float(c) for c in coefficients)
    if key == "pinhole":
        if any(c != 0.0 for c in coefficients) or len(coefficients) > 1:
            raise ValueError("pinhole takes no distortion coefficients")
        return PinholeModel(fx, fy, cx, cy)
    if len(coefficients) != cls.n_coefficients:
        raise ValueError(
            f"{cls.name} needs {cls.n_coefficients} coefficients, found {len(coefficients)}"
        )
    return cls(fx, fy, cx, cy, *coefficients)


# --------------------------------------------------------------------------------------------
# camera.txt
# --------------------------------------------------------------------------------------------


@dataclass
class CameraCalibration:
    """Contents of a camera.txt.

    ``model`` carries absolute pixel intrinsics of the *input* image; ``output_K`` (3, 3) is set
    only for ``output_mode == "pinhole"`` (absolute pixels of the output size).
    """

    model: CameraModel
    input_size: tuple[int, int]  # (w, h)
    output_mode: str  # "crop" | "full" | "none" | "pinhole"
    output_size: tuple[int, int]  # (w, h)
    output_K: FloatArray | None = None
    path: str | None = field(default=None, compare=False)


_PREFIXES = {
    "kannalabrandt": ("KannalaBrandt", 8),
    "radtan": ("RadTan", 8),
    "equidistant": ("EquiDistant", 8),
    "fov": ("FOV", 5),
    "pinhole": ("Pinhole", 5),
}


def _parse_floats(tokens: list[str], path: Path, line: int) -> list[float]:
    values = []
    for tok in tokens:
        try:
            v = float(tok)
        except ValueError:
            raise InputError(path, f"not a number: {tok!r}", line=line) from None
        if not math.isfinite(v):
            raise InputError(path, f"not a finite number: {tok!r}", line=line)
        values.append(v)
    return values


def _is_number(tok: str) -> bool:
    try:
        float(tok)
    except ValueError:
        return False
    return True


def _parse_size(tokens: list[str], path: Path, line: int, what: str) -> tuple[int, int]:
    if len(tokens) != 2:
        raise InputError(path, f"expected '{what}_width {what}_height', found {len(tokens)} values",
                         line=line)
    try:
        w, h = int(tokens[0]), int(tokens[1])
    except ValueError:
        raise InputError(path, f"{what} size must be two integers, found {' '.join(tokens)!r}",
                         line=line) from None
    if w <= 0 or h <= 0:
        raise InputError(path, f"{what} size must be positive, found {w}x{h}", line=line)
    return w, h


def _to_absolute(fx: float, fy: float, cx: float, cy: float, w: int, h: int
                 ) -> tuple[float, float, float, float]:
    """Relative intrinsics (iff cx < 1 and cy < 1) → absolute pixels with DSO's −0.5 offset."""
    if cx < 1.0 and cy < 1.0:
        return fx * w, fy * h, cx * w - 0.5, cy * h - 0.5
    return fx, fy, cx, cy


def read_camera_txt(path: str | Path) -> CameraCalibration:
    """Parse a DSO camera.txt (every line-1 form of DSO; relative or absolute intrinsics).

    Line 1: 8 bare numbers (RadTan), 5 bare numbers (Pinhole if ω == 0 else FOV), or a model
    prefix (KannalaBrandt, RadTan, EquiDistant, FOV, Pinhole) followed by its numbers.
    Line 2: ``in_w in_h``. Line 3: ``crop`` | ``full`` | ``none`` | ``fx fy cx cy 0``
    (an output pinhole, same relative/absolute rule). Line 4: ``out_w out_h`` (optional for
    ``none``, which requires it to equal the input size). Raises InputError(path, …, line).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "camera calibration file not found")
    try:
        text = path.read_text(encoding="utf-8", errors="strict")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot read: {exc}") from None
    lines = [(i + 1, ln.split()) for i, ln in enumerate(text.splitlines())]
    lines = [(n, toks) for n, toks in lines if toks and not toks[0].startswith("#")]
    if len(lines) < 3:
        raise InputError(path, f"expected at least 3 non-empty lines, found {len(lines)}")

    n1, toks = lines[0]
    if _is_number(toks[0]):  # bare form: every token must be a number
        values = _parse_floats(toks, path, n1)
        if len(values) == 8:
            name = "radtan"
        elif len(values) == 5:
            name = "pinhole" if values[4] == 0.0 else "fov"
        else:
            raise InputError(path, f"expected 5 or 8 numbers, found {len(values)}", line=n1)
    else:
        key = toks[0].lower()
        if key not in _PREFIXES:
            raise InputError(path, f"unknown camera model {toks[0]!r} (known: "
                             f"{', '.join(v[0] for v in _PREFIXES.values())})", line=n1)
        name = key
        expected = _PREFIXES[key][1]
        values = _parse_floats(toks[1:], path, n1)
        if key == "pinhole" and len(values) == 4:
            values.append(0.0)
        if len(values) != expected:
            raise InputError(path, f"{_PREFIXES[key][0]} needs {expected} numbers, "
                             f"found {len(values)}", line=n1)
        if key == "pinhole" and values[4] != 0.0:
            raise InputError(path, "Pinhole's fifth value must be 0", line=n1)

    n2, toks2 = lines[1]
    w_in, h_in = _parse_size(toks2, path, n2, "input")
    fx, fy, cx, cy = _to_absolute(*values[:4], w_in, h_in)
    if fx <= 0 or fy <= 0:
        raise InputError(path, f"focal lengths must be positive, found fx={fx:g} fy={fy:g}",
                         line=n1)
    coeffs = tuple(values[4:]) if name != "pinhole" else ()
    model = make_model(name, fx, fy, cx, cy, coeffs)

    n3, toks3 = lines[2]
    output_K = None
    if len(toks3) == 1 and toks3[0].lower() in ("crop", "full", "none"):
        mode = toks3[0].lower()
        out_vals = None
    elif len(toks3) == 5 and all(_is_number(t) for t in toks3):
        mode = "pinhole"
        out_vals = _parse_floats(toks3, path, n3)
    else:
        raise InputError(path, f"expected 'crop', 'full', 'none' or 'fx fy cx cy 0', "
                         f"found {' '.join(toks3)!r}", line=n3)

    if len(lines) >= 4:
        n4, toks4 = lines[3]
        w_out, h_out = _parse_size(toks4, path, n4, "output")
    elif mode == "none":
        n4, (w_out, h_out) = n3, (w_in, h_in)
    else:
        raise InputError(path, "missing line 4 'out_width out_height'")
    if len(lines) > 4:
        raise InputError(path, "unexpected extra line", line=lines[4][0])

    if mode == "none" and (w_out, h_out) != (w_in, h_in):
        raise InputError(path, f"'none' needs output size = input size, found {w_out}x{h_out} vs "
                         f"{w_in}x{h_in}", line=n4)
    if out_vals is not None:
        ofx, ofy, ocx, ocy = _to_absolute(*out_vals[:4], w_out, h_out)
        if ofx <= 0 or ofy <= 0:
            raise InputError(path, "output focal lengths must be positive", line=n3)
        output_K = np.array([[ofx, 0, ocx], [0, ofy, ocy], [0, 0, 1]], dtype=np.float64)
    return CameraCalibration(model, (w_in, h_in), mode, (w_out, h_out), output_K, str(path))


def write_camera_txt(
    path: str | Path,
    model: CameraModel,
    input_size: tuple[int, int],
    output_mode: str = "none",
    output_size: tuple[int, int] | None = None,
    output_K: FloatArray | None = None,
) -> None:
    """Write a camera.txt in DSO's prefixed form with *relative* intrinsics.

    ``output_mode`` "pinhole" needs ``output_K`` (absolute pixels of ``output_size``).
    Convention: relative = (fx/w, fy/h, (cx+0.5)/w, (cy+0.5)/h), the inverse of the reader.
    """
    if output_mode not in OUTPUT_MODES:
        raise ValueError(f"output_mode must be one of {OUTPUT_MODES}, got {output_mode!r}")
    w, h = input_size
    out_w, out_h = output_size if output_size is not None else input_size

    def rel(fx: float, fy: float, cx: float, cy: float, w_: int, h_: int) -> list[float]:
        return [fx / w_, fy / h_, (cx + 0.5) / w_, (cy + 0.5) / h_]

    def fmt(vals: list[float] | tuple[float, ...]) -> str:
        return " ".join(repr(float(v)) for v in vals)

    intr = rel(model.fx, model.fy, model.cx, model.cy, w, h)
    if intr[2] >= 1.0 or intr[3] >= 1.0:
        raise ValueError("principal point outside the image cannot be written in relative form")
    coeffs = model.coefficients if model.n_coefficients else (0.0,)
    line1 = f"{model.name} {fmt(intr)} {fmt(coeffs)}"
    if output_mode == "pinhole":
        if output_K is None:
            raise ValueError("output_mode 'pinhole' needs output_K")
        k = np.asarray(output_K, dtype=np.float64)
        line3 = fmt(rel(k[0, 0], k[1, 1], k[0, 2], k[1, 2], out_w, out_h)) + " 0"
    else:
        line3 = output_mode
    Path(path).write_text(f"{line1}\n{w} {h}\n{line3}\n{out_w} {out_h}\n", encoding="utf-8")


# --------------------------------------------------------------------------------------------
# rectification
# --------------------------------------------------------------------------------------------


def _k_from_rect(x0: float, x1: float, y0: float, y1: float, w: int, h: int) -> FloatArray:
    """Pinhole K whose pixel centres 0..w−1 / 0..h−1 span the normalised rectangle."""
    fx = (w - 1.0) / (x1 - x0)
    fy = (h - 1.0) / (y1 - y0)
    return np.array([[fx, 0.0, -x0 * fx], [0.0, fy, -y0 * fy], [0.0, 0.0, 1.0]])


def _rect_border(x0: float, x1: float, y0: float, y1: float, n: int
                 ) -> tuple[FloatArray, FloatArray]:
    t = np.linspace(0.0, 1.0, n)
    xs = x0 + (x1 - x0) * t
    ys = y0 + (y1 - y0) * t
    bx = np.concatenate([xs, xs, np.full(n, x0), np.full(n, x1)])
    by = np.concatenate([np.full(n, y0), np.full(n, y1), ys, ys])
    return bx, by


class Undistorter:
    """Rectifies input images of a ``CameraCalibration`` to a pinhole output camera.

    Output camera (attributes ``K`` (3,3) float64, ``width``, ``height``):

    * ``crop``: the largest normalised rectangle whose every pixel maps inside the input.
      Algorithm: start from the rectangle through the undistorted midpoints of the input
      edges (enlarged by 5 %) and shrink each side by 0.2 % while any sample of the
      rectangle's border maps beyond that side of the input (u < 0 → left side, v > h−1 →
      bottom side, …); at most 5000 steps.
    * ``full``: the bounding rectangle of the undistorted input border (whole input visible;
      invalid output pixels are 0). Impossible when the input covers ≥ 180°.
    * ``none``: passthrough, no resampling (as DSO); output = input size, K = input K.
    * ``pinhole``: the explicit output K from camera.txt.

    Maps: for every output pixel, the distorted input coordinate (float32), built once.
    Sources outside [0, w_in−1] × [0, h_in−1] are invalid and rendered 0 (``valid_mask``).
    """

    def __init__(self, calibration: CameraCalibration) -> None:
        self.calibration = calibration
        model = calibration.model
        w_in, h_in = calibration.input_size
        self.width, self.height = calibration.output_size
        self.passthrough = calibration.output_mode == "none"
        where = calibration.path or "camera calibration"
        if self.passthrough:
            self.K = model.K
            self.map_x = self.map_y = None
            self.valid_mask = np.ones((self.height, self.width), dtype=bool)
            return
        if calibration.output_mode == "pinhole":
            assert calibration.output_K is not None
            self.K = np.asarray(calibration.output_K, dtype=np.float64).copy()
        elif calibration.output_mode == "crop":
            self.K = self._optimal_k_crop(model, w_in, h_in, where)
        elif calibration.output_mode == "full":
            self.K = self._optimal_k_full(model, w_in, h_in, where)
        else:
            raise ValueError(f"unknown output mode {calibration.output_mode!r}")
        self.map_x, self.map_y, self.valid_mask = self._build_maps(model, w_in, h_in)

    # -- output camera ---------------------------------------------------------------------

    def _optimal_k_crop(self, model: CameraModel, w_in: int, h_in: int, where: str) -> FloatArray:
        mid_u = np.array([0.0, w_in - 1.0, (w_in - 1) / 2.0, (w_in - 1) / 2.0])
        mid_v = np.array([(h_in - 1) / 2.0, (h_in - 1) / 2.0, 0.0, h_in - 1.0])
        mx, my = model.from_pixels(mid_u, mid_v)
        if not (np.all(np.isfinite(mx)) and np.all(np.isfinite(my))):
            raise InputError(where, "crop: cannot undistort the input edge midpoints")
        x0, x1, y0, y1 = 1.05 * mx[0], 1.05 * mx[1], 1.05 * my[2], 1.05 * my[3]
        if not (x0 < 0 < x1 and y0 < 0 < y1):
            raise InputError(where, "crop: the principal point lies outside the input image")
        step = 0.998
        for _ in range(5000):
            bx, by = _rect_border(x0, x1, y0, y1, 200)
            u, v = model.to_pixels(bx, by)
            bad = ~(np.isfinite(u) & np.isfinite(v))
            left = bool(np.any(u < 0.0) or np.any(bad))
            right = bool(np.any(u > w_in - 1.0) or np.any(bad))
            top = bool(np.any(v < 0.0) or np.any(bad))
            bottom = bool(np.any(v > h_in - 1.0) or np.any(bad))
            if not (left or right or top or bottom):
                break
            x0 = x0 * step if left else x0
            x1 = x1 * step if right else x1
            y0 = y0 * step if top else y0
            y1 = y1 * step if bottom else y1
        else:
            raise InputError(where, "crop: no valid output rectangle found")
        return _k_from_rect(x0, x1, y0, y1, self.width, self.height)

    def _optimal_k_full(self, model: CameraModel, w_in: int, h_in: int, where: str) -> FloatArray:
        bu, bv = _rect_border(0.0, w_in - 1.0, 0.0, h_in - 1.0, 400)
        bx, by = model.from_pixels(bu, bv)
        if not (np.all(np.isfinite(bx)) and np.all(np.isfinite(by))):
            raise InputError(where, "full: the input covers 180° or more; use 'crop'")
        return _k_from_rect(bx.min(), bx.max(), by.min(), by.max(), self.width, self.height)

    # -- maps ------------------------------------------------------------------------------

    def _build_maps(self, model: CameraModel, w_in: int, h_in: int
                    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        k_inv = np.linalg.inv(self.K)
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64),
                           np.arange(self.height, dtype=np.float64))
        x = k_inv[0, 0] * u + k_inv[0, 1] * v + k_inv[0, 2]
        y = k_inv[1, 1] * v + k_inv[1, 2]
        with np.errstate(invalid="ignore", over="ignore"):
            ud, vd = model.to_pixels(x, y)
            valid = (np.isfinite(ud) & np.isfinite(vd) & (ud >= 0.0) & (ud <= w_in - 1.0)
                     & (vd >= 0.0) & (vd <= h_in - 1.0))
        map_x = np.where(valid, ud, -10.0).astype(np.float32)
        map_y = np.where(valid, vd, -10.0).astype(np.float32)
        return np.ascontiguousarray(map_x), np.ascontiguousarray(map_y), valid

    # -- per frame -------------------------------------------------------------------------

    def undistort(self, image: FloatArray) -> FloatArray:
        """(h_in, w_in) image (any real dtype) → (height, width) float32, bilinear; invalid → 0."""
        w_in, h_in = self.calibration.input_size
        if image.shape[:2] != (h_in, w_in) or image.ndim != 2:
            raise ValueError(f"expected a ({h_in}, {w_in}) grey image, got shape {image.shape}")
        img = np.ascontiguousarray(image, dtype=np.float32)
        if self.passthrough:
            return img.copy() if img is image else img
        out = cv2.remap(img, self.map_x, self.map_y, interpolation=cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REPLICATE)
        out[~self.valid_mask] = 0.0
        return out


def scale_intrinsics(K: np.ndarray, size: tuple[int, int], new_size: tuple[int, int]
                     ) -> np.ndarray:
    """K (3, 3) of the same camera at ``new_size`` (W, H) from ``size``, pixel centres kept
    (``(c + 0.5)·s − 0.5``): the intrinsics on a resized image, e.g. DIS's working grid."""
    sx, sy = new_size[0] / size[0], new_size[1] / size[1]
    Ks = np.eye(3)
    Ks[0, 0], Ks[1, 1] = K[0, 0] * sx, K[1, 1] * sy
    Ks[0, 2], Ks[1, 2] = (K[0, 2] + 0.5) * sx - 0.5, (K[1, 2] + 0.5) * sy - 0.5
    return Ks

