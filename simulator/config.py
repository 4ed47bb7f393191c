"""The scene description (``sample_sessions/<name>/scene.yaml``) and its loader.

A scene fixes everything a render needs: image size, nominal and true
cameras, the bench geometry (rig, test object positions, arm, LAZMA-LR, sun,
terrain), the per-session kinematic error and the sensor effects. Any scalar
marked :data:`Rand` may be a number or a random draw, ``{normal: [mean, sd]}``
or ``{uniform: [lo, hi]}``; draws come from the session seed (see
:func:`simulator.rng.stream`), so one scene renders into many sessions.
"""
from __future__ import annotations

from pathlib import Path
from typing import Literal, Union

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field

__all__ = ["Scene", "load_scene", "draw", "scene_path"]

SAMPLE_ROOT = Path(__file__).resolve().parent.parent / "sample_sessions"


class _M(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Normal(_M):
    normal: tuple[float, float]


class Uniform(_M):
    uniform: tuple[float, float]


Rand = Union[float, Normal, Uniform]


def draw(value: Rand, rng: np.random.Generator) -> float:
    """Resolve a :data:`Rand` scalar with ``rng`` (a plain number is returned as is)."""
    if isinstance(value, Normal):
        return float(rng.normal(value.normal[0], value.normal[1]))
    if isinstance(value, Uniform):
        return float(rng.uniform(value.uniform[0], value.uniform[1]))
    return float(value)


class ImageCfg(_M):
    width: int
    height: int
    bit_depth: Literal[8, 16] = 8
    supersample: int = Field(3, ge=1, le=6, description="sub-pixels per pixel along each axis")
    row_chunk: int = Field(64, description="image rows per ray batch (memory vs. overhead)")
    adaptive: bool = Field(False, description="sample smooth terrain once per pixel away from edges "
                           "(see render.needs_supersampling); everything else is supersampled")
    edge_contrast: float = Field(0.2, description="radiance range in a 3x3 neighbourhood that counts as an edge")


class Intrinsics(_M):
    fx: float
    fy: float
    cx: float
    cy: float


class TrueCamera(_M):
    """Deviation of a true camera from the nominal one."""

    fx_rel: Rand = 1.0
    fy_equals_fx: bool = True
    fy_rel: Rand = 1.0
    dcx_px: Rand = 0.0
    dcy_px: Rand = 0.0
    dist: tuple[Rand, Rand, Rand, Rand, Rand] = (0.0, 0.0, 0.0, 0.0, 0.0)


class CamerasCfg(_M):
    nominal: Intrinsics
    left_true: TrueCamera = TrueCamera()
    right_true: TrueCamera = TrueCamera()


class RigCfg(_M):
    """Nominal stereo rig in OSKM, plus its true deviations."""

    center_oskm_mm: tuple[float, float, float]
    yaw_deg: float = Field(description="azimuth of the mean optical axis, from +Y towards +X")
    depression_deg: float = Field(description="angle of the optical axes below the horizontal")
    baseline_mm: float = 200.0
    convergence_deg: float = Field(0.0, description="total toe-in of the two optical axes")
    right_rot_err_deg: Rand = 0.0
    baseline_err_mm: Rand = 0.0
    left_rot_err_deg: Rand = 0.0


class Dots(_M):
    pitch_mm: float = 50.0
    first_mm: tuple[float, float] = (25.0, 25.0)
    count: tuple[int, int]
    diameter_mm: float = 16.0


class BoardMarker(_M):
    id: int
    center_mm: tuple[float, float]
    size_mm: float = 30.0
    rotation_deg: float = 0.0


class Aruco(_M):
    dictionary: str = "DICT_4X4_50"
    markers: list[BoardMarker]


class Board(_M):
    """A planar board, exactly as in the session spec's ``test_object.boards``."""

    name: str
    origin_mm: tuple[float, float, float]
    u_axis: tuple[float, float, float]
    v_axis: tuple[float, float, float]
    size_mm: tuple[float, float]
    dots: Dots
    aruco: Aruco


class PlacedPose(_M):
    """A rigid pose in OSKM: ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``, then ``origin``."""

    origin_oskm_mm: tuple[float, float, float]
    yaw_deg: float = 0.0
    pitch_deg: float = 0.0
    roll_deg: float = 0.0


class Rod(_M):
    """A cylinder (occluder) between two points of the reference test-object frame."""

    p0_mm: tuple[float, float, float]
    p1_mm: tuple[float, float, float]
    radius_mm: float
    albedo: float = 0.35


class Blob(_M):
    """A dark elliptic blob (spurious dot look-alike) lying on the terrain, OSKM."""

    center_oskm_mm: tuple[float, float]
    radius_mm: float
    albedo: float = 0.04


class TestObjectCfg(_M):
    boards: list[Board]
    thickness_mm: float = 8.0
    white: float = 0.85
    black: float = 0.04
    side_albedo: float = 0.5
    positions: dict[str, PlacedPose]
    reference_position: str = "to_center"
    occluders: list[Rod] = []
    blobs: list[Blob] = []


class MarkCfg(_M):
    id: int
    center: tuple[float, float, float]
    normal: tuple[float, float, float]
    up: tuple[float, float, float]
    size_mm: float = 36.0


class KinematicErrorCfg(_M):
    r_scale: Rand = 1.0
    dr_mm: Rand = 0.0


class BracketCfg(_M):
    """A box fixed to the arm beside the GZU (PSKM), with a fine random texture on every face."""

    center_pskm_mm: tuple[float, float, float]
    size_mm: tuple[float, float, float]
    albedo_contrast: float = Field(0.35, description="half-range of the texture's albedo about 0.5")


class ManipulatorCfg(_M):
    marks_pskm_mm: dict[str, MarkCfg]
    dictionary: str = "DICT_4X4_50"
    gzu_center_pskm_mm: tuple[float, float, float]
    gzu_top_pskm_mm: tuple[float, float, float]
    gzu_size_mm: tuple[float, float] = Field((80.0, 100.0), description="GZU box extent along PSKM X, Y")
    gzu_pattern: Literal["random", "checker_side", "stripes", "sectors"] = Field(
        "random", description="what the GZU carries: a fine random texture on the top face (random); a coarse "
        "2 x 4 checker on each side face and a plain top (checker_side); plain faces with three painted stripes "
        "(stripes); a top face of a few large plain sectors whose straight edges run through the axis, and the "
        "side checker (sectors)")
    gzu_sectors: int = Field(4, ge=2, description="number of sectors on the top face (gzu_pattern sectors)")
    brackets: list[BracketCfg] = Field([], description="boxes fixed to the GZU (they move with it), e.g. a "
                                       "textured bracket beside it some tens of mm below its top face")
    stem_radius_mm: float = Field(14.0, description="radius of the vertical link from the wrist down to the GZU "
                                  "top; a thick one hides much of the top face from the cameras")
    limits: dict[str, tuple[float, float]]
    kinematic_error: KinematicErrorCfg = KinematicErrorCfg()
    mast_top_z_mm: float = 150.0


class Command(_M):
    az_deg: float
    r_mm: float
    h_mm: float


class Pose(Command):
    name: str


class SurveyCfg(_M):
    dem_x_mm: tuple[float, float]
    dem_y_mm: tuple[float, float]
    dem_cell_mm: float = 5.0
    truth_cell_mm: float = 2.0
    n_targets: int = 5
    n_manual: int = 40
    n_dem_targets: int = 3
    pick_noise_px: float = 0.3


class TerrainCfg(_M):
    base_z_mm: float = -750.0
    fine_x_mm: tuple[float, float]
    fine_y_mm: tuple[float, float]
    extent_x_mm: tuple[float, float] = (-3500.0, 3500.0)
    extent_y_mm: tuple[float, float] = (-800.0, 6500.0)
    fine_cell_mm: float = 2.0
    coarse_cell_mm: float = 25.0
    relief_octaves: list[tuple[float, float]] = Field(
        [(600.0, 18.0), (150.0, 6.0), (40.0, 1.5), (10.0, 0.4)],
        description="(cell_mm, amplitude_mm) of smooth random height octaves")
    craters: int = 12
    crater_radius_mm: tuple[float, float] = (25.0, 160.0)
    crater_depth_ratio: float = 0.2
    rocks: int = 40
    rock_radius_mm: tuple[float, float] = (6.0, 45.0)
    rock_height_ratio: float = 0.6
    albedo_mean: float = 0.32
    albedo_octaves: list[tuple[float, float]] = Field(
        [(300.0, 0.18), (60.0, 0.15), (12.0, 0.15), (3.0, 0.15), (1.0, 0.12)],
        description="(cell_mm, relative amplitude) of albedo noise octaves")
    texture_cell_mm: float = 0.5
    coarse_texture_cell_mm: float = 4.0


class SunCfg(_M):
    azimuth_deg: float = Field(description="direction towards the sun, from +Y towards +X")
    elevation_deg: float
    irradiance: float = 1.0
    ambient: float = 0.12


class LazmaCfg(_M):
    window_center_oskm_mm: tuple[float, float, float]
    box_size_mm: tuple[float, float] = (220.0, 160.0)
    box_yaw_deg: float = 0.0
    window_radius_mm: float = 30.0
    clearance_mm: float = 40.0
    control_daz_deg: Rand = 0.8
    control_dr_mm: Rand = 5.0


class EffectsCfg(_M):
    psf_sigma_px: float = 0.6
    full_well_e: float = 12000.0
    read_noise_e: float = 5.0
    vignetting: float = 0.2
    exposure: float = 1.0


class Requirements(_M):
    target_error_mm: float = 15.0
    lazma_error_mm: float = 4.0


class RigChange(_M):
    """How the true rig and arm of one session of a series differ from the series' own.

    Rotations are small angles about the x, y, z axes applied in that order (deg); a camera's
    about its own axes, the rig's (both cameras) about OSKM's axes through the midpoint of the
    two centres. The arm's radial error becomes ``r·r_scale·(1 + arm_r_scale_rel) + dr_mm +
    arm_dr_mm``.
    """

    left_rot_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    right_rot_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    left_dc_px: tuple[float, float] = (0.0, 0.0)
    right_dc_px: tuple[float, float] = (0.0, 0.0)
    left_f_rel: float = Field(0.0, description="relative change of fx and fy")
    right_f_rel: float = 0.0
    right_shift_mm: tuple[float, float, float] = Field((0.0, 0.0, 0.0), description="right centre, OSKM")
    rig_rot_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rig_shift_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    arm_r_scale_rel: float = 0.0
    arm_dr_mm: float = 0.0


class HistoryCfg(_M):
    """One session of a series: the rig, the arm's radial error and the terrain come from
    ``truth_seed`` (shared by the series), everything else (sensor noise, picks, LAZMA control,
    GZU texture) from the session seed; ``change`` then moves the true rig and arm."""

    truth_seed: int
    taken_at: str | None = Field(None, description="written to session.yaml as is")
    change: RigChange = RigChange()


class Scene(_M):
    """A whole scene, as read from ``scene.yaml``."""

    scene_format: Literal["simulator-scene/1"] = "simulator-scene/1"
    id: str
    description: str = ""
    seed: int = 1
    image: ImageCfg
    cameras: CamerasCfg
    rig: RigCfg
    test_object: TestObjectCfg
    manipulator: ManipulatorCfg
    registration_poses: list[Pose]
    survey: SurveyCfg
    terrain: TerrainCfg
    sun: SunCfg
    lazma: LazmaCfg
    effects: EffectsCfg = EffectsCfg()
    requirements: Requirements = Requirements()
    render_survey: bool = True
    render_lazma: bool = True
    registration_limit: int | None = None
    calibration_images: bool = Field(True, description="false: the calibration truth (frames, marks) without "
                                     "the images (a test that feeds the stages from truth; no valid session)")
    registration_images: bool = Field(True, description="false: the registration truth (poses, marks) without "
                                      "the images (as calibration_images)")
    history: HistoryCfg | None = Field(None, description="a session of a series (absent: a lone session)")


def scene_path(scene: str | Path) -> Path:
    """Resolve a scene name (``sample_sessions/<name>/scene.yaml``) or a path."""
    p = Path(scene)
    named = SAMPLE_ROOT / str(scene) / "scene.yaml"
    if len(p.parts) == 1 and not p.suffix and named.is_file():
        return named
    if p.suffix in (".yaml", ".yml") or p.is_file():
        return p
    if (p / "scene.yaml").is_file():
        return p / "scene.yaml"
    return named


def load_scene(scene: str | Path) -> Scene:
    """Read and validate a scene file (name or path)."""
    path = scene_path(scene)
    with open(path) as f:
        data = yaml.safe_load(f)
    return Scene.model_validate(data)
