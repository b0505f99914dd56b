"""USD export: a stage whose ``UsdVol.Volume`` points at the level ``.vdb`` files.

The stage (``pip install usd-core``)::

    /<name>                  Volume, the default prim; extent = the levels' world box
        field:<grid> -> /<name>/<grid>
        variantSet "lod" = { "progressive", "level<L>", ..., "level0" }
            progressive:     /<name>/<grid>.filePath time-sampled, frame n = file n
                             (coarsest first, so playing the frames refines)
            level<k>:        /<name>/<grid>.filePath = that level's file, no time samples
    /<name>/<grid>           OpenVDBAsset, fieldName <grid>, fieldClass fogVolume

``progressive`` is selected by default: Blender's USD importer turns the time samples
into a volume sequence (its files are numbered ``name_0001.vdb`` ... for that). Time
samples cannot live outside the variant set: a stronger local opinion would hide the
variants' values.

Transform: the world frame of every level, its full affine (voxel size, orientation and
position; see :mod:`haarvol.io.exports.openvdb`), is its ``.vdb`` grid transform, which every
USD renderer and Blender apply inside the prim's space, so the prim's own transform is the
identity: it carries no xformOp (one would apply the affine twice), and a marker's world
position is the prim's local-to-world (identity) after the grid's index-to-world. The
``extent`` is the axis-aligned box around every level's voxel cells in that world. The stage
is Z-up, which is superior for a RAS+ frame, and ``metersPerUnit`` says what the affine's
unit is (0.001: millimetres, as in DICOM and NIfTI). A stage of an oriented store says so in
the prim's ``customData``: ``haarvol = {frame = "RAS", sourceFrame = ...}`` (what the source
said); a store without a frame writes exactly what it did before world frames.
Asset paths are relative to the stage.
"""

from __future__ import annotations

import os
import re
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from haarvol.atomic import atomic_path
from haarvol.errors import FormatError, InvalidInputError, MissingDependencyError
from haarvol.volume.geometry import Geometry

__all__ = ["UsdLevel", "write_usd_stage", "validate_stage", "variant_name", "require_usd", "DEFAULT_VARIANT"]

DEFAULT_VARIANT = "progressive"
_FORMATS = {".usda": "usda", ".usd": "usdc", ".usdc": "usdc"}


def require_usd() -> Any:
    """The ``pxr`` package (usd-core's; Blender's own inside Blender), or MissingDependencyError."""
    bpy = sys.modules.get("bpy")
    expose = getattr(getattr(bpy, "utils", None), "expose_bundled_modules", None)
    if expose is not None:
        # inside Blender use Blender's own pxr: a second USD build in one process clashes
        expose()
    try:
        from pxr import Gf, Sdf, Tf, Usd, UsdGeom, UsdVol  # noqa: F401
    except ImportError as exc:
        raise MissingDependencyError(f"USD export needs usd-core ({exc}): pip install 'haarvol[io]'") from exc
    import pxr

    return pxr


@dataclass(frozen=True)
class UsdLevel:
    """One level of the stage: its number (the frame), its ``.vdb`` file, its world box."""

    level: int
    number: int
    path: Path
    box_min: tuple[float, float, float]   # world (x, y, z)
    box_max: tuple[float, float, float]


def variant_name(level: int) -> str:
    return f"level{level}"


def _identifier(name: str) -> str:
    ident = re.sub(r"\W", "_", name)
    return ident if ident and not ident[0].isdigit() else f"_{ident}"


def _asset(target: Path, stage_dir: Path) -> str:
    relative = os.path.relpath(target.resolve(), stage_dir.resolve()).replace(os.sep, "/")
    return relative if relative.startswith("../") else f"./{relative}"


def write_usd_stage(
    path: str | Path,
    levels: Sequence[UsdLevel],
    *,
    name: str = "volume",
    grids: Sequence[str] = ("density",),
    meters_per_unit: float = 0.001,
    frames_per_second: float = 24.0,
    geometry: Geometry | None = None,
) -> Path:
    """Write the stage described in the module docstring to ``path`` (``.usda`` text,
    ``.usd``/``.usdc`` binary), atomically. ``levels`` in any order; every ``.vdb`` must
    exist (the validators check that the assets resolve). ``geometry``: the store's world
    frame, named in the prim's ``customData`` unless it is the unknown one."""
    pxr = require_usd()
    Sdf, Usd, UsdGeom, UsdVol, Gf = pxr.Sdf, pxr.Usd, pxr.UsdGeom, pxr.UsdVol, pxr.Gf
    path = Path(path)
    fmt = _FORMATS.get(path.suffix.lower())
    if fmt is None:
        raise InvalidInputError(f"{path}: a USD stage is .usda, .usd or .usdc")
    if not levels:
        raise InvalidInputError(f"{path}: no levels to put on the stage")
    if not grids:
        raise InvalidInputError(f"{path}: no grids to reference")
    if not meters_per_unit > 0:
        raise InvalidInputError(f"{path}: meters_per_unit must be positive, got {meters_per_unit}")
    ordered = sorted(levels, key=lambda lv: lv.number)
    if len({lv.number for lv in ordered}) != len(ordered) or len({lv.level for lv in ordered}) != len(ordered):
        raise InvalidInputError(f"{path}: levels and their numbers must be distinct, got "
                                f"{[(lv.level, lv.number) for lv in ordered]}")
    for lv in ordered:
        if not Path(lv.path).is_file():
            raise FormatError(f"{path}: level {lv.level} file {lv.path} does not exist")
    stage_dir = path.parent if str(path.parent) else Path(".")
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, float(meters_per_unit))
    stage.SetStartTimeCode(ordered[0].number)
    stage.SetEndTimeCode(ordered[-1].number)
    stage.SetTimeCodesPerSecond(frames_per_second)
    stage.SetFramesPerSecond(frames_per_second)
    root = f"/{_identifier(name)}"
    volume = UsdVol.Volume.Define(stage, root)
    stage.SetDefaultPrim(volume.GetPrim())
    if geometry is not None and geometry.frame != "unknown":
        volume.GetPrim().SetCustomDataByKey("haarvol:frame", geometry.frame)
        volume.GetPrim().SetCustomDataByKey("haarvol:sourceFrame", geometry.source_frame)
    low = np.min([lv.box_min for lv in ordered], axis=0)
    high = np.max([lv.box_max for lv in ordered], axis=0)
    volume.CreateExtentAttr([Gf.Vec3f(*map(float, low)), Gf.Vec3f(*map(float, high))])
    field_paths = {grid: f"{root}/{_identifier(grid)}" for grid in grids}
    for grid, field_path in field_paths.items():
        volume.CreateFieldRelationship(grid, Sdf.Path(field_path))
    assets = {lv.number: Sdf.AssetPath(_asset(Path(lv.path), stage_dir)) for lv in ordered}
    variants = volume.GetPrim().GetVariantSets().AddVariantSet("lod")
    # coarse ... full after the sequence: the order the issue and a UI list them in
    for variant in [DEFAULT_VARIANT] + [variant_name(lv.level) for lv in ordered]:
        variants.AddVariant(variant)
        variants.SetVariantSelection(variant)
        with variants.GetVariantEditContext():
            for grid, field_path in field_paths.items():
                asset = UsdVol.OpenVDBAsset.Define(stage, field_path)
                asset.CreateFieldNameAttr(grid)
                asset.CreateFieldClassAttr(UsdVol.Tokens.fogVolume)
                file_path = asset.CreateFilePathAttr()
                if variant == DEFAULT_VARIANT:
                    for number, value in assets.items():
                        file_path.Set(value, Usd.TimeCode(number))
                else:
                    level = next(lv for lv in ordered if variant_name(lv.level) == variant)
                    file_path.Set(assets[level.number])
    variants.SetVariantSelection(DEFAULT_VARIANT)
    layer = stage.GetRootLayer()
    layer.documentation = "haarvol scene export: levels as time samples and as the variant set 'lod'"
    with atomic_path(path) as temp:
        if fmt == "usda":
            temp.write_text(layer.ExportToString())
        else:
            # Sdf picks the file format by extension, which the temporary name lacks
            with tempfile.TemporaryDirectory(dir=stage_dir) as scratch:
                staged = Path(scratch) / f"stage.{fmt}"
                if not layer.Export(str(staged)):
                    raise FormatError(f"{path}: USD could not write the stage")
                os.replace(staged, temp)
    return path


def validate_stage(path: str | Path) -> tuple[list[str], list[str]]:
    """Run every registered ``pxr.UsdValidation`` validator (the engine of
    ``usdchecker``) on the stage at ``path``: ``(errors, warnings)`` as messages."""
    pxr = require_usd()
    from pxr import UsdValidation

    try:
        stage = pxr.Usd.Stage.Open(str(path))
    except pxr.Tf.ErrorException as exc:
        raise FormatError(f"{path}: USD cannot open the stage: {str(exc).strip()}") from None
    if stage is None:
        raise FormatError(f"{path}: USD cannot open the stage")
    registry = UsdValidation.ValidationRegistry()
    context = UsdValidation.ValidationContext(registry.GetOrLoadAllValidators())
    errors: list[str] = []
    warnings: list[str] = []
    for issue in context.Validate(stage):
        text = f"{issue.GetName()}: {issue.GetMessage()}"
        (errors if issue.GetType() == UsdValidation.ValidationErrorType.Error else warnings).append(text)
    return errors, warnings
