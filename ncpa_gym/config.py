"""Typed configuration of an NCPA environment and the six registered presets (the contract: docs/env_contract.md)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass


@dataclass(frozen=True)
class NCPAConfig:
    """Physics of one NCPA environment. Defaults are the paper's (Table 1, Sect. 5.1)."""

    focal_plane: str = "SI"
    """'SI' (standard imaging), 'PC' (perfect coronagraph) or 'VVC' (charge-2 vector vortex, ELT pupil)."""
    dynamic: bool = False
    """False: a fresh static screen at every reset. True: one frozen-flow layer that keeps moving."""
    r0: float = 95.0
    """Fried parameter of the NCPA spectrum in metres at the science wavelength."""
    outer_scale: float = 500.0
    """Von Karman outer scale L0 in metres."""
    wind_speed: float = 0.0
    """Frozen-flow speed in m/s (dynamic envs only; their preset default is 10)."""
    num_modes: int = 55
    """Number of Zernike modes of the modal DM (Noll 4.. or Noll 2.. when tip/tilt is kept)."""
    noise: bool = False
    """Photon noise on (signal + background), then the mean background subtracted."""
    remove_tip_tilt: bool = True
    """Remove tip and tilt from every screen (piston is always removed)."""
    pupil_pixels: int = 48
    """Pupil sampling across the 39.3 m grid (48: 0.82 m pixels; Nyquist at 24 lambda/D)."""
    wavelength: float = 11e-6
    """Science wavelength in metres (monochromatic)."""
    frame_rate: float = 10.0
    """Frames per second (dt = 1 / frame_rate)."""
    star_flux: float = 3.67e9
    """Photons per frame through the full pupil (mag_N = 1)."""
    background: float = 1.0e8
    """Background photons per pixel per frame."""
    pixels_per_lambda_d: float = 3.0
    """Focal-plane sampling."""
    field_of_view: float = 5.5
    """Half width of the focal-plane field in lambda/D (5.5 at 3 px per lambda/D gives 33 x 33)."""

    def __post_init__(self):
        def positive(name):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")

        if self.focal_plane not in ("SI", "PC", "VVC"):
            raise ValueError(f"focal_plane must be 'SI', 'PC' or 'VVC', got {self.focal_plane!r}")
        for name in ("dynamic", "noise", "remove_tip_tilt"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be a bool, got {getattr(self, name)!r}")
        for name in ("r0", "outer_scale", "wavelength", "frame_rate", "star_flux", "pixels_per_lambda_d",
                     "field_of_view"):
            positive(name)
        if isinstance(self.wind_speed, bool) or not isinstance(self.wind_speed, (int, float)) \
                or not math.isfinite(self.wind_speed) or self.wind_speed < 0:
            raise ValueError(f"wind_speed must be a finite number >= 0, got {self.wind_speed!r}")
        if not self.dynamic and self.wind_speed != 0:
            raise ValueError("wind_speed applies to dynamic envs only; a static env has no wind")
        if not isinstance(self.background, (int, float)) or isinstance(self.background, bool) \
                or not math.isfinite(self.background) or self.background < 0:
            raise ValueError(f"background must be a finite number >= 0, got {self.background!r}")
        for name, low in (("num_modes", 1), ("pupil_pixels", 16)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
        if self.num_modes > 300:
            raise ValueError(f"num_modes must be at most 300, got {self.num_modes}")
        pixels_per_step = self.wind_speed / self.frame_rate / (39.3 / self.pupil_pixels)
        if pixels_per_step > 8:
            raise ValueError(f"wind_speed moves the screen {pixels_per_step:.1f} pixels per frame; at most 8 supported")

    @property
    def first_noll(self) -> int:
        return 4 if self.remove_tip_tilt else 2

    @property
    def dt(self) -> float:
        return 1.0 / self.frame_rate

    def replace(self, _caller: str = "NCPAConfig.replace", _also_valid: tuple[str, ...] = (),
                **changes) -> "NCPAConfig":
        """``dataclasses.replace`` that names the valid keywords when a key is unknown.

        An unknown key raises a ``TypeError`` worded as Python words it ("``_caller``() got an
        unexpected keyword argument 'NAME'"), so that libraries which retry without an optional
        keyword they pass (TorchRL's ``GymEnv`` passes ``frameskip``) recognise it. The message
        lists ``_also_valid`` (keywords the caller took out before) beside the fields.
        """
        valid = [f.name for f in dataclasses.fields(self)]
        unknown = [key for key in changes if key not in valid]
        if unknown:
            also = f" (also unknown: {', '.join(map(repr, unknown[1:]))})" if len(unknown) > 1 else ""
            raise TypeError(f"{_caller}() got an unexpected keyword argument {unknown[0]!r}{also}; "
                            f"valid NCPA env keywords: {', '.join(sorted(valid + list(_also_valid)))}")
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


PRESETS: dict[str, NCPAConfig] = {
    "StaticSI": NCPAConfig(focal_plane="SI"),
    "DynamicSI": NCPAConfig(focal_plane="SI", dynamic=True, wind_speed=10.0),
    "StaticPC": NCPAConfig(focal_plane="PC"),
    "DynamicPC": NCPAConfig(focal_plane="PC", dynamic=True, wind_speed=10.0),
    "StaticVVC": NCPAConfig(focal_plane="VVC", noise=True),
    "DynamicVVC": NCPAConfig(focal_plane="VVC", dynamic=True, wind_speed=10.0, noise=True),
}
"""The registered environments, ``NCPA-{name}-v0``."""
