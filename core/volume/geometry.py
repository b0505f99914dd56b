"""The world frame of a volume: where its voxels lie in millimetres, and in which frame.

One module owns these maths (numpy only); readers, the store, the writers and the
commands import them and derive no affine of their own.

Conventions (docs/FORMATS.md, "The world frame"):

- ``affine @ (z, y, x, 1) = (X, Y, Z, 1)``: haarvol's ``(z, y, x)`` voxel indices, the
  CENTRE of a voxel, to world millimetres. Columns are the index axes z, y, x; rows the
  world axes X, Y, Z. NIfTI affines map ``(i, j, k) = (x, y, z)`` indices: the first three
  columns reversed (:meth:`Geometry.nifti_affine`, :meth:`Geometry.from_nifti_affine`).
- ``frame`` ``"RAS"``: RAS+ as NIfTI and nibabel use it (+X right, +Y anterior, +Z
  superior; a DICOM LPS+ position is ``diag(-1, -1, 1)`` of it). ``"unknown"``: the source
  has no orientation; its affine is :meth:`Geometry.from_spacing`'s, haarvol's implicit
  frame before world frames existed.
- ``spacing`` ``(dz, dy, dx)`` is the column norms of the affine.
- Level k (a level-k voxel covers ``2**k`` full-resolution voxels per axis) puts its voxel
  ``i`` at the centre of those it covers, full-resolution index ``2**k i + (2**k - 1) / 2``.

NIfTI's orientation fields (sform, qform, their codes and precedence as nibabel applies
them) are read into a :class:`NiftiFrame`, which a geometry read from a NIfTI keeps so that
writing it back reproduces them bit for bit.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from haarvol.errors import FormatError, HaarvolError, InvalidInputError
from haarvol.volume.source import VolumeSource

__all__ = ["Geometry", "NiftiFrame", "FRAMES", "NIFTI_CODES", "geometry_of", "qform_affine", "affine_qform",
           "shortest"]

FRAMES = ("RAS", "unknown")
# xform codes of NIfTI-1, in the words of the standard (nifti1.h)
NIFTI_CODES = {0: "unknown", 1: "scanner", 2: "aligned", 3: "talairach", 4: "mni", 5: "template"}
# an index axis whose direction cosine with its nearest world axis is below 1 - this is oblique
_OBLIQUE_TOLERANCE = 1e-6
# nibabel's threshold below which w**2 of a qform quaternion is taken as 0 (float32 fields)
_QUATERNION_THRESHOLD = float(np.finfo(np.float32).eps) * 3
# the largest deviation from orthonormal directions a qform can absorb: float32 rounding, not shear
_QFORM_TOLERANCE = 1e-5
_LABELS = (("L", "R"), ("P", "A"), ("I", "S"))
_WORDS = {"L": "left", "R": "right", "P": "posterior", "A": "anterior", "I": "inferior", "S": "superior"}
# (z, y, x) index columns <-> NIfTI (i, j, k) = (x, y, z) columns
_REVERSE = np.array([[0.0, 0.0, 1.0, 0.0], [0.0, 1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])

Affine = tuple[tuple[float, float, float, float], ...]


@dataclass(frozen=True)
class NiftiFrame:
    """The orientation fields of a NIfTI-1 header, as stored (float32 values as floats).

    ``srow`` is ``srow_x, srow_y, srow_z``; ``quatern`` is ``quatern_b, c, d``; ``qoffset``
    is ``qoffset_x, y, z``; ``pixdim`` is ``pixdim[0:4]`` (``pixdim[0]`` is qfac).
    """

    sform_code: int
    qform_code: int
    srow: tuple[tuple[float, float, float, float], tuple[float, float, float, float],
                tuple[float, float, float, float]]
    quatern: tuple[float, float, float]
    qoffset: tuple[float, float, float]
    pixdim: tuple[float, float, float, float]

    @property
    def zooms(self) -> tuple[float, float, float]:
        """``(dx, dy, dz)`` as nibabel reads pixdim[1:4]: by size, and 0 (unset) as 1."""
        dx, dy, dz = (abs(p) if p != 0 else 1.0 for p in self.pixdim[1:4])
        return dx, dy, dz

    @property
    def code(self) -> int:
        """The code of the field that gives the affine: the sform's if it is > 0, else the qform's."""
        return self.sform_code if self.sform_code > 0 else max(self.qform_code, 0)

    def geometry(self) -> Geometry:
        """The geometry these fields give, in nibabel's precedence: the sform if ``sform_code >
        0``, else the qform if ``qform_code > 0``, else the unknown frame of the zooms. A field
        that gives no valid affine (singular, a quaternion longer than 1) is passed over, and
        ``source_frame`` says why."""
        dx, dy, dz = self.zooms
        # kept only where JSON (a store) can hold it: garbage in fields a code 0 leaves unused is not
        values = [v for row in self.srow for v in row] + [*self.quatern, *self.qoffset, *self.pixdim]
        kept = self if all(map(math.isfinite, values)) and 0 <= min(self.sform_code, self.qform_code) else None
        unusable: list[str] = []
        for name, code in (("sform", self.sform_code), ("qform", self.qform_code)):
            if code <= 0:
                continue
            try:
                if name == "sform":
                    affine = np.eye(4)
                    affine[:3] = np.array(self.srow, dtype=np.float64)
                else:
                    qfac = self.pixdim[0] if self.pixdim[0] in (-1.0, 1.0) else 1.0  # nibabel reads others as 1
                    affine = qform_affine(self.quatern, self.qoffset, qfac, (dx, dy, dz))
                words = f"NIfTI {name} (code {code}, {NIFTI_CODES.get(code, 'not a NIfTI code')})"
                return Geometry.from_nifti_affine(affine, "RAS", words, nifti=kept, where=name)
            except FormatError as exc:
                unusable.append(f"{name} code {code} unusable: {exc}")
        words = "; ".join(unusable) if unusable else "sform and qform codes 0"
        return replace(Geometry.from_spacing((dz, dy, dx)), source_frame=f"NIfTI ({words})", nifti=kept)

    def to_dict(self) -> dict[str, Any]:
        return {"sform_code": self.sform_code, "qform_code": self.qform_code, "srow": [list(r) for r in self.srow],
                "quatern": list(self.quatern), "qoffset": list(self.qoffset), "pixdim": list(self.pixdim)}

    @classmethod
    def from_dict(cls, d: object, where: str = "nifti") -> NiftiFrame:
        if not isinstance(d, Mapping):
            raise FormatError(f"{where}: expected an object, found {type(d).__name__}")
        found = [d.get(key) for key in ("sform_code", "qform_code")]
        codes = [c for c in found if isinstance(c, int) and not isinstance(c, bool) and 0 <= c <= 32767]
        if len(codes) != 2:
            raise FormatError(f"{where}: sform_code and qform_code must be integers 0..32767, found {found}")
        srow = _numbers(d.get("srow"), (3, 4), f"{where}.srow", FormatError)
        quatern = _numbers(d.get("quatern"), (3,), f"{where}.quatern", FormatError)
        qoffset = _numbers(d.get("qoffset"), (3,), f"{where}.qoffset", FormatError)
        pixdim = _numbers(d.get("pixdim"), (4,), f"{where}.pixdim", FormatError)
        (r0, r1, r2), (b, c, q), (ox, oy, oz), (p0, p1, p2, p3) = (
            srow.tolist(), quatern.tolist(), qoffset.tolist(), pixdim.tolist())
        return cls(codes[0], codes[1], (tuple(r0), tuple(r1), tuple(r2)), (b, c, q), (ox, oy, oz),
                   (p0, p1, p2, p3))


@dataclass(frozen=True)
class Geometry:
    """A volume's world frame (the module docs give the conventions).

    ``affine`` maps ``(z, y, x, 1)`` voxel centres to world millimetres; ``frame`` is
    ``"RAS"`` or ``"unknown"``; ``source_frame`` says in words what the source said (``"NIfTI
    sform (code 1, scanner)"``, ``"DICOM LPS"``, ``"hdr"``, ``"none"``). ``nifti`` is the
    header the geometry was read from, if it was (full resolution: a level or a region of
    it keeps it as provenance, and only the unchanged geometry writes it back verbatim).
    """

    affine: Affine
    frame: str
    source_frame: str
    nifti: NiftiFrame | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        _checked_frame(self.frame, "geometry.frame", InvalidInputError)
        matrix = _checked_affine(self.affine, "geometry.affine", InvalidInputError)
        # stored as plain floats, so that equal geometries compare (and hash) equal
        object.__setattr__(self, "affine", _as_affine(matrix))

    @classmethod
    def from_spacing(cls, spacing: Sequence[float], source_frame: str = "none") -> Geometry:
        """The unknown frame: ``(X, Y, Z) = (x dx, y dy, z dz)``, voxel (0, 0, 0) at the origin."""
        dz, dy, dx = (float(s) for s in spacing)
        return cls(((0.0, 0.0, dx, 0.0), (0.0, dy, 0.0, 0.0), (dz, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)),
                   "unknown", source_frame)

    @classmethod
    def from_nifti_affine(cls, affine: NDArray[Any] | Sequence[Sequence[float]], frame: str, source_frame: str, *,
                          nifti: NiftiFrame | None = None, where: str = "NIfTI affine") -> Geometry:
        """The geometry of an affine that maps NIfTI ``(i, j, k) = (x, y, z)`` indices; a
        malformed one is a FormatError naming ``where``."""
        matrix = np.asarray(affine, dtype=np.float64)
        if matrix.shape != (4, 4):
            raise FormatError(f"{where}: expected a 4x4 affine, found shape {matrix.shape}")
        zyx = _checked_affine(matrix @ _REVERSE, where, FormatError)
        return cls(_as_affine(zyx), _checked_frame(frame, "frame", FormatError), source_frame, nifti)

    @property
    def matrix(self) -> NDArray[np.float64]:
        """The affine as a new 4x4 float64 array."""
        return np.array(self.affine, dtype=np.float64)

    def nifti_affine(self) -> NDArray[np.float64]:
        """The affine of NIfTI ``(i, j, k) = (x, y, z)`` indices (as nibabel's ``img.affine``)."""
        reversed_columns: NDArray[np.float64] = self.matrix @ _REVERSE
        return reversed_columns

    @property
    def spacing(self) -> tuple[float, float, float]:
        """``(dz, dy, dx)``: the column norms of the affine."""
        dz, dy, dx = (math.hypot(*column) for column in self.matrix[:3, :3].T.tolist())
        return dz, dy, dx

    @property
    def origin(self) -> tuple[float, float, float]:
        """The world position ``(X, Y, Z)`` of the centre of voxel (0, 0, 0)."""
        x, y, z = (row[3] for row in self.affine[:3])
        return x, y, z

    @property
    def right_handed(self) -> bool:
        """Whether the index axes x, y, z form a right-handed system in the world (RAS+ is
        right-handed: a radiological LAS volume is not)."""
        return bool(np.linalg.det(self.nifti_affine()[:3, :3]) > 0)

    @property
    def oblique(self) -> bool:
        """Whether an index axis is not parallel to a world axis (beyond 1e-6 of its cosine)."""
        rzs = self.matrix[:3, :3]
        cosines = np.abs(rzs) / np.linalg.norm(rzs, axis=0)
        return bool(np.any(cosines.max(axis=0) < 1 - _OBLIQUE_TOLERANCE))

    def axis_codes(self) -> str:
        """The world direction each index axis x, y, z increases towards, e.g. ``"RAS"`` or
        ``"LPS"``: nibabel's ``aff2axcodes`` of :meth:`nifti_affine` (the nearest world axis,
        strongest index axis first)."""
        rzs = self.nifti_affine()[:3, :3]
        zooms = np.sqrt(np.sum(rzs * rzs, axis=0))
        u, s, vt = np.linalg.svd(rzs / zooms)
        rotation = u @ vt  # the closest shear-free matrix (polar decomposition); non-singular by construction
        codes = ["", "", ""]
        for index_axis in np.argsort(np.min(-(rotation**2), axis=0), kind="stable"):
            column = rotation[:, index_axis]
            world = int(np.argmax(np.abs(column)))
            codes[index_axis] = _LABELS[world][1 if column[world] > 0 else 0]
            rotation[world, :] = 0
        return "".join(codes)

    def level(self, k: int) -> Geometry:
        """The geometry of level ``k``: voxel ``i`` at the centre of the full-resolution voxels
        ``2**k i .. 2**k i + 2**k - 1`` it covers."""
        if isinstance(k, bool) or not isinstance(k, int) or k < 0:
            raise InvalidInputError(f"level {k!r}: expected an integer >= 0")
        if k == 0:
            return self
        size = float(2**k)
        scale = np.diag([size, size, size, 1.0])
        scale[:3, 3] = (size - 1) / 2
        return replace(self, affine=_as_affine(self.matrix @ scale))

    def translated(self, start: Sequence[int]) -> Geometry:
        """The geometry of the region whose first voxel is ``start`` ``(z, y, x)`` of this one."""
        if len(start) != 3 or not all(isinstance(s, numbers.Integral) for s in start):
            raise InvalidInputError(f"region start {tuple(start)!r}: expected three integers (z, y, x)")
        if not any(start):
            return self
        shift = np.eye(4)
        shift[:3, 3] = [float(s) for s in start]
        return replace(self, affine=_as_affine(self.matrix @ shift))

    def describe(self) -> list[tuple[str, str]]:
        """The frame in words, as ``(label, text)`` lines for ``haarvol info``."""
        if self.frame == "unknown":
            lines = [("frame", f"unknown (source: {self.source_frame}): no anatomical orientation")]
        else:
            codes = self.axis_codes()
            towards = ", ".join(f"{axis} towards {_WORDS[code]}" for axis, code in zip("xyz", codes))
            lines = [("frame", f"{self.frame} (source: {self.source_frame})"), ("axes", f"{codes}: {towards}")]
        lines.append(("origin", "(" + ", ".join(shortest(v) for v in self.origin) + ") mm, the centre of voxel 0"))
        if self.oblique:
            lines.append(("oblique", "the full affine is kept; not axis-aligned"))
        return lines

    def summary(self) -> dict[str, Any]:
        """:meth:`to_dict` with what :meth:`describe` says, for JSON."""
        return {**self.to_dict(), "axis_codes": self.axis_codes(), "origin": list(self.origin),
                "oblique": self.oblique}

    def to_dict(self) -> dict[str, Any]:
        """The geometry as JSON (lists); :meth:`from_dict` reads it back exactly."""
        out: dict[str, Any] = {"affine": [list(row) for row in self.affine], "frame": self.frame,
                               "source_frame": self.source_frame}
        if self.nifti is not None:
            out["nifti"] = self.nifti.to_dict()
        return out

    @classmethod
    def from_dict(cls, d: object, where: str = "geometry") -> Geometry:
        """Read :meth:`to_dict`'s JSON, validated; a malformed field is a FormatError naming it."""
        if not isinstance(d, Mapping):
            raise FormatError(f"{where}: expected an object, found {type(d).__name__}")
        frame = _checked_frame(d.get("frame"), f"{where}.frame", FormatError)
        affine = _checked_affine(d.get("affine"), f"{where}.affine", FormatError)
        source_frame = d.get("source_frame", "none")
        if not isinstance(source_frame, str):
            raise FormatError(f"{where}.source_frame: expected a string, found {source_frame!r}")
        nifti = None if d.get("nifti") is None else NiftiFrame.from_dict(d["nifti"], f"{where}.nifti")
        return cls(_as_affine(affine), frame, source_frame, nifti)


def geometry_of(source: VolumeSource) -> Geometry:
    """A source's ``geometry``, or the unknown frame of its ``spacing`` where it has none."""
    found = getattr(source, "geometry", None)
    if isinstance(found, Geometry):
        return found
    return Geometry.from_spacing(source.spacing)


def shortest(value: float) -> str:
    """``value`` in the fewest digits that read back as it: as a float32 where it is one
    (a spacing read from a float32 field prints as ``1.914``, not ``1.9140000343322754``)."""
    single = np.float32(value)
    return str(single) if float(single) == value else repr(float(value))


def qform_affine(quatern: Sequence[float], offset: Sequence[float], qfac: float, zooms: Sequence[float]
                 ) -> NDArray[np.float64]:
    """The NIfTI ``(i, j, k)`` affine of a qform, computed as nibabel's ``get_qform`` does (in
    long double, rounded to float64 at the end, so that the two agree bit for bit): ``a``
    completes the unit quaternion ``(a, b, c, d)``, and ``qfac`` flips the k axis."""
    bcd = np.array([float(q) for q in quatern], dtype=np.longdouble)
    w2 = 1.0 - bcd @ bcd
    if abs(w2) < _QUATERNION_THRESHOLD:
        a = np.longdouble(0.0)
    elif w2 < 0:
        b, c, d = (float(q) for q in quatern)
        raise FormatError(f"quatern_b, c, d ({b}, {c}, {d}): b*b + c*c + d*d = {float(1 - w2)}, expected at most 1")
    else:
        a = np.sqrt(w2)
    rotation = _quaternion_matrix(a, *bcd)
    vox = np.array([float(z) for z in zooms])
    vox[-1] *= qfac
    out = np.eye(4)
    out[:3, :3] = rotation @ np.diag(vox)
    out[:3, 3] = [float(o) for o in offset]
    return out


def affine_qform(nifti_affine: NDArray[Any]
                 ) -> tuple[tuple[float, float, float], tuple[float, float, float], float, tuple[float, float, float]]:
    """``(quatern (b, c, d), offset, qfac, zooms (dx, dy, dz))`` of a NIfTI ``(i, j, k)`` affine,
    as nibabel's ``set_qform`` computes them; an InvalidInputError if the axes are not
    orthogonal (a qform cannot hold shear)."""
    rzs = np.asarray(nifti_affine, dtype=np.float64)[:3, :3]
    zooms = np.sqrt(np.sum(rzs * rzs, axis=0))
    rotation = rzs / zooms
    qfac = 1.0 if np.linalg.det(rotation) > 0 else -1.0
    rotation[:, -1] *= qfac
    if np.abs(rotation.T @ rotation - np.eye(3)).max() > _QFORM_TOLERANCE:
        raise InvalidInputError("the affine's axes are not orthogonal: a qform cannot represent it")
    u, _, vt = np.linalg.svd(rotation)
    a, b, c, d = _matrix_quaternion(u @ vt)
    ox, oy, oz = (float(v) for v in np.asarray(nifti_affine, dtype=np.float64)[:3, 3])
    dx, dy, dz = (float(z) for z in zooms)
    return (b, c, d), (ox, oy, oz), qfac, (dx, dy, dz)


def _quaternion_matrix(w: np.longdouble, x: np.longdouble, y: np.longdouble, z: np.longdouble
                       ) -> NDArray[np.longdouble]:
    # nibabel's quat2mat, term for term, so that qform affines agree with it bit for bit
    nq = w * w + x * x + y * y + z * z
    if nq < np.finfo(np.float64).eps:
        return np.eye(3, dtype=np.longdouble)
    s = 2.0 / nq
    sx, sy, sz = x * s, y * s, z * s
    wx, wy, wz = w * sx, w * sy, w * sz
    xx, xy, xz = x * sx, x * sy, x * sz
    yy, yz, zz = y * sy, y * sz, z * sz
    return np.array([[1.0 - (yy + zz), xy - wz, xz + wy],
                     [xy + wz, 1.0 - (xx + zz), yz - wx],
                     [xz - wy, yz + wx, 1.0 - (xx + yy)]])


def _matrix_quaternion(rotation: NDArray[np.float64]) -> tuple[float, float, float, float]:
    # nibabel's mat2quat (Bar-Itzhack): the eigenvector of the largest eigenvalue, w >= 0
    qxx, qyx, qzx, qxy, qyy, qzy, qxz, qyz, qzz = rotation.flat
    k = np.array([[qxx - qyy - qzz, 0, 0, 0],
                  [qyx + qxy, qyy - qxx - qzz, 0, 0],
                  [qzx + qxz, qzy + qyz, qzz - qxx - qyy, 0],
                  [qyz - qzy, qzx - qxz, qxy - qyx, qxx + qyy + qzz]]) / 3.0
    values, vectors = np.linalg.eigh(k)
    q = vectors[[3, 0, 1, 2], np.argmax(values)]
    if q[0] < 0:
        q = -q
    w, x, y, z = (float(v) for v in q)
    return w, x, y, z


def _numbers(value: object, shape: tuple[int, ...], where: str, error: type[HaarvolError]) -> NDArray[np.float64]:
    """``value`` (nested lists or an array) as finite float64 of ``shape``, or ``error``."""
    try:
        items = np.asarray(value, dtype=np.float64) if not isinstance(value, (str, bytes, Mapping)) else None
    except (TypeError, ValueError):
        items = None
    if items is None or items.shape != shape or isinstance(value, bool):
        raise error(f"{where}: expected {' x '.join(map(str, shape))} numbers, found {value!r}")
    if not np.all(np.isfinite(items)):
        raise error(f"{where}: expected finite numbers, found {items.tolist()}")
    return items


def _checked_frame(frame: object, where: str, error: type[HaarvolError]) -> str:
    if not isinstance(frame, str) or frame not in FRAMES:
        raise error(f"{where}: expected one of {', '.join(map(repr, FRAMES))}, found {frame!r}")
    return frame


def _checked_affine(affine: object, where: str, error: type[HaarvolError]) -> NDArray[np.float64]:
    """``affine`` as a 4x4 float64 array if it is finite, affine and non-singular, else ``error``."""
    matrix = _numbers(affine, (4, 4), where, error)
    if matrix[3].tolist() != [0.0, 0.0, 0.0, 1.0]:
        raise error(f"{where}: the last row must be 0 0 0 1, found {matrix[3].tolist()}")
    singular = np.linalg.svd(matrix[:3, :3], compute_uv=False)
    if not singular[-1] > singular[0] * 3 * np.finfo(np.float64).eps:
        raise error(f"{where}: the 3x3 part {matrix[:3, :3].tolist()} is singular (a voxel of no volume)")
    return matrix


def _as_affine(matrix: NDArray[np.float64]) -> Affine:
    rows = tuple((float(r[0]), float(r[1]), float(r[2]), float(r[3])) for r in matrix.tolist())
    return rows
