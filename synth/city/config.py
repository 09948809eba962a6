"""Typed configuration of a synthetic city (:class:`CityConfig`), recorded whole in ``city.json``.

``CityConfig`` nests the ALS settings (:class:`~synth.city.als.AlsParams`), the ground scanner
(:class:`~synth.city.ground.GroundParams`, chosen by a named profile, :data:`SCANNER_PROFILES`),
the difficulty options (:class:`Difficulty`, preset :data:`DIFFICULTY_PRESETS`) and the town style
(:data:`STYLES`). Every default reproduces the city that ``agloc synth`` made before these options
existed, bit for bit (same seed → same files).

Difficulty options; the defaults are those of the original city (no georeferencing error or drift; one new
building, ``car_change`` 0.2, ``tree_removed`` 0.15, ``park_share`` 0.08, 6 m of relief):

- **georeferencing**: the ALS is displaced against the world in which the ground scans are taken by
  a rigid motion: a horizontal offset of ``georef_offset_m`` in a random direction, ``georef_dz_m``
  vertically and a rotation of ``georef_rot_deg`` about the city centre. ``poses.csv`` holds the true
  pose *in the ALS frame* (where the scan fits the ALS); ``ground/scan_info.csv`` holds the pose the
  scanner's own georeferencing reports (``mls_*``), and ``city.json["georef"]`` the motion applied.
  A rotation about the city centre displaces the edges most (0.05° → 0.43 m at 495 m, the corner of
  a 700 m city), so ``hard`` keeps it small and takes the 0–1° heading error from the MLS drift.
- **MLS drift**: the mobile scanner's pose error varies smoothly along each walk (amplitude
  ``mls_drift_m`` in position, ``mls_drift_deg`` in heading, wavelengths 80–250 m), so frames
  accumulated into one submap are slightly inconsistent with each other (the central frame is exact).
- **temporal change**: ``buildings_new`` / ``buildings_removed`` buildings near the walks exist only
  in the ground / ALS epoch; ``car_change`` of the cars near walks are removed and as many moved;
  ``cars_added`` of the empty parking slots near walks get a ground-only car; ``tree_removed`` of
  the trees near walks are gone; seasonal crowns: ground-epoch crowns are scaled by
  ``crown_scale_ground`` and stop a ray with probability ``crown_stop_ground`` (leaf-off).
- **partial views**: ``park_share`` of blocks are parks (trees only), ``square_share`` wide paved
  squares (nothing but poles), so walks pass open places; corners are where walks turn.
- **slopes**: ``terrain_relief_m`` is the relief of the long-wavelength terrain (default 6 m).
- **overhangs**: ``overhang_share`` of buildings get a canopy slab over the sidewalk (arcade roof,
  1.5–3 m beyond the façade, 3–4.5 m up) and, when taller than 8 m, balconies on the upper floors.
"""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass, field, fields
from typing import Any

from synth.city.als import AlsParams
from synth.city.ground import GroundParams

DEFAULT_ORIGIN: tuple[float, float] = (700000.0, 5660000.0)
"""UTM 11N SW corner of the city (near Calgary), metres."""
BASE_ELEVATION_M: float = 1045.0
"""Height of the city datum (terrain mean) in output coordinates, metres."""


@dataclass
class Difficulty:
    """What makes registration hard in reality (metres, degrees, fractions in [0, 1])."""

    georef_offset_m: float = 0.0
    """Horizontal offset of the ALS against the ground world, metres, in a random direction."""
    georef_dz_m: float = 0.0
    """Vertical offset of the ALS against the ground world, metres, with a random sign."""
    georef_rot_deg: float = 0.0
    """Rotation of the ALS about the city centre against the ground world, degrees, with a random sign."""
    mls_drift_m: float = 0.0
    """Amplitude of the smooth MLS position error along each walk, metres (:class:`Drift`); 0: none."""
    mls_drift_deg: float = 0.0
    """Amplitude of the smooth MLS heading error along each walk, degrees (:class:`Drift`); 0: none."""
    buildings_new: int = 1
    """Buildings near the walks present only in the ground epoch (count, at most; the first is the one nearest
    the middle of the first walk)."""
    buildings_removed: int = 0
    """Buildings near the walks present only in the ALS epoch, i.e. demolished since (count, at most)."""
    car_change: float = 0.2
    """Fraction in [0, 1] of the cars within 60 m of a walk (of all cars when under 5 are) removed from the ground
    epoch (at least one when > 0), and as many others moved 6.5–13 m along the street."""
    cars_added: float = 0.0
    """Fraction in [0, 1] of the empty parking slots within 60 m of a walk that get a ground-epoch-only car."""
    tree_removed: float = 0.15
    """Fraction in [0, 1] of the trees within 60 m of a walk that are gone in the ground epoch (ALS only)."""
    crown_scale_ground: float = 1.0
    """Factor on every tree crown's radii in the ground epoch (< 1: leaf-off season); ALS crowns are unscaled."""
    crown_stop_ground: float = 0.45
    """Probability in [0, 1] that a ground ray hitting a crown surface stops there (else it passes through);
    the ALS uses 0.45."""
    park_share: float = 0.08
    """Probability in [0, 1] that a city block is a park (trees only); the ``parks`` style uses at least 0.35."""
    square_share: float = 0.0
    """Probability in [0, 1] that a city block is an open paved square (nothing inside, no street trees along it)."""
    terrain_relief_m: float = 6.0
    """Relief of the long-wavelength terrain (4 sinusoids, 300–1200 m), metres: their amplitudes sum to
    0.5–1 × this; the ``hills`` style uses at least 40."""
    overhang_share: float = 0.0
    """Probability in [0, 1] that a building gets a canopy slab 1.5–3 m beyond its façades, 3–4.5 m up (lower on
    short buildings), and, when taller than 8 m, balconies on the upper floors."""


DIFFICULTY_PRESETS: dict[str, Difficulty] = {
    "none": Difficulty(),
    "hard": Difficulty(georef_offset_m=0.6, georef_dz_m=0.15, georef_rot_deg=0.05, mls_drift_m=0.3,
                       mls_drift_deg=0.8, buildings_new=4, buildings_removed=4, car_change=0.35,
                       cars_added=0.3, tree_removed=0.25, crown_scale_ground=0.7, crown_stop_ground=0.25,
                       park_share=0.12, square_share=0.08, terrain_relief_m=25.0, overhang_share=0.4),
}
"""Named difficulty presets (``agloc synth --difficulty``); per-option flags override them."""

SCANNER_PROFILES: dict[str, GroundParams] = {
    # Velodyne VLP-16 on a backpack: the historical default
    "vlp16": GroundParams(),
    # Velodyne HDL-32E on a car roof: down-tilted FOV +10.67°…−30.67°
    "hdl32": GroundParams(n_beams=32, elev_min_deg=-30.67, elev_max_deg=10.67, az_step_deg=0.16,
                          max_range_m=100.0, sensor_height_m=2.3),
    # Ouster OS1-64 on a car roof: ±16.6°, 1024 columns, 120 m
    "os64": GroundParams(n_beams=64, elev_min_deg=-16.6, elev_max_deg=16.6, az_step_deg=0.3515625,
                         max_range_m=120.0, sensor_height_m=2.4),
    # Ouster OS1-128 on a backpack: ±22.5°, 1024 columns, 120 m
    "os128": GroundParams(n_beams=128, elev_min_deg=-22.5, elev_max_deg=22.5, az_step_deg=0.3515625,
                          max_range_m=120.0, sensor_height_m=2.0),
    # Livox Avia handheld: solid state, non-repetitive rosette in a 70° cone facing forward, 80 m
    "livox": GroundParams(pattern="solid_state", cone_deg=70.0, rays_per_frame=24_000, max_range_m=80.0,
                          sensor_height_m=1.6, elev_min_deg=-35.0, elev_max_deg=35.0),
    # Livox Mid-40 on a car roof: solid state, rosette in a narrow 38.4° cone facing forward, 90 m
    "mid40": GroundParams(pattern="solid_state", cone_deg=38.4, rays_per_frame=10_000, max_range_m=90.0,
                          sensor_height_m=2.2, elev_min_deg=-19.2, elev_max_deg=19.2),
    # Livox Horizon on a car roof: solid state, an 81.7° wide and 25.1° tall field facing forward, 100 m
    "horizon": GroundParams(pattern="solid_state", cone_deg=81.7, cone_vertical_deg=25.1, rays_per_frame=24_000,
                            max_range_m=100.0, sensor_height_m=2.1, elev_min_deg=-12.55, elev_max_deg=12.55),
    # Hesai-like 32 beams on a mapping-van roof, tilted down (+5°…−40°), 60 m
    "van32": GroundParams(n_beams=32, elev_min_deg=-40.0, elev_max_deg=5.0, az_step_deg=0.2,
                          max_range_m=60.0, sensor_height_m=3.0),
}
"""Named ground scanner profiles (``agloc synth --scanner``)."""

STYLES: tuple[str, ...] = ("mixed", "grid", "irregular", "suburban", "industrial", "parks", "river", "hills")
"""Town styles (``agloc synth --style``); ``mixed`` is the historical default (see :mod:`.layout`)."""


@dataclass
class CityConfig:
    """Everything that defines a synthetic city besides the seed and the output folder."""

    size_m: float = 1000.0
    crs: str | None = None
    trajectory_km: float = 3.0
    n_trajectories: int | None = None
    origin: tuple[float, float] = DEFAULT_ORIGIN
    base_elevation_m: float = BASE_ELEVATION_M
    style: str = "mixed"
    scanner: str = "vlp16"
    difficulty_preset: str = "none"
    als: AlsParams = field(default_factory=AlsParams)
    ground: GroundParams = field(default_factory=GroundParams)
    difficulty: Difficulty = field(default_factory=Difficulty)

    def validate(self) -> CityConfig:
        """Raise ``ValueError`` on an unusable setting; returns ``self``."""
        if self.size_m <= 0 or self.als.density <= 0 or self.trajectory_km <= 0:
            raise ValueError("size_m, als.density and trajectory_km must be positive")
        if self.style not in STYLES:
            raise ValueError(f"unknown style {self.style!r}; one of {', '.join(STYLES)}")
        if not 0.0 <= self.als.overlap < 0.95:
            raise ValueError("als.overlap must lie in [0, 0.95)")
        if self.ground.pattern not in ("rotating", "solid_state"):
            raise ValueError(f"unknown scanner pattern {self.ground.pattern!r}")
        d = self.difficulty
        if d.park_share + d.square_share > 1.0:
            raise ValueError("park_share + square_share must not exceed 1")
        return self

    def to_json(self) -> dict[str, Any]:
        """The whole config as plain JSON types (recorded as ``city.json["config"]``)."""
        out = asdict(self)
        out["origin"] = list(self.origin)
        return out


def scanner_profile(name: str, **overrides: Any) -> GroundParams:
    """A copy of the named :data:`SCANNER_PROFILES` entry with ``overrides`` applied."""
    if name not in SCANNER_PROFILES:
        raise ValueError(f"unknown scanner {name!r}; one of {', '.join(SCANNER_PROFILES)}")
    return dataclasses.replace(SCANNER_PROFILES[name], **overrides)


def difficulty_preset(name: str, **overrides: Any) -> Difficulty:
    """A copy of the named :data:`DIFFICULTY_PRESETS` entry with ``overrides`` applied."""
    if name not in DIFFICULTY_PRESETS:
        raise ValueError(f"unknown difficulty {name!r}; one of {', '.join(DIFFICULTY_PRESETS)}")
    return dataclasses.replace(DIFFICULTY_PRESETS[name], **overrides)


_LEGACY_GROUND = {"max_points_per_scan": "max_points", "window_m": "window_m",
                  "frame_spacing_m": "frame_spacing_m", "scan_spacing_m": "scan_spacing_m"}


def config_from_kwargs(size_m: float | None = None, config: CityConfig | None = None, **kw: Any) -> CityConfig:
    """Build a :class:`CityConfig` from ``generate_city``'s keyword arguments.

    Accepts the historical keywords (``als_density``, ``crs``, ``trajectory_km``, ``n_trajectories``,
    ``origin``, ``max_points_per_scan``, ``window_m``, ``frame_spacing_m``, ``scan_spacing_m``,
    ``base_elevation_m``) and any :class:`CityConfig` field (``difficulty=Difficulty(...)``,
    ``ground=scanner_profile("os128")``, ``style=…``) on top of ``config`` (or the defaults); ``size_m`` (metres) overrides the
    config's when given; unknown keywords raise ``TypeError``.
    """
    cfg = dataclasses.replace(config) if config is not None else CityConfig()
    if size_m is not None:
        cfg.size_m = float(size_m)
    top = {f.name for f in fields(CityConfig)} - {"size_m"}
    ground: dict[str, Any] = {}
    for k, v in kw.items():
        if k == "als_density":
            cfg.als = dataclasses.replace(cfg.als, density=float(v))
        elif k in _LEGACY_GROUND:
            ground[_LEGACY_GROUND[k]] = v
        elif k in top:
            setattr(cfg, k, v)
        else:
            raise TypeError(f"generate_city() got an unexpected keyword argument {k!r}")
    if ground:
        cfg.ground = dataclasses.replace(cfg.ground, **ground)
    return cfg.validate()


__all__ = ["BASE_ELEVATION_M", "CityConfig", "DEFAULT_ORIGIN", "DIFFICULTY_PRESETS", "Difficulty",
           "SCANNER_PROFILES", "STYLES", "config_from_kwargs", "difficulty_preset", "scanner_profile"]
