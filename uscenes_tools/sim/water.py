"""Per-session water, light and seabed conditions.

Each USCenes session is one dive: the water (per-channel attenuation, backscatter colour,
turbidity), the light (depth, sun, the ROV's lamps), marine snow and the sediment stay the
same for all its scenes. Sessions 2, 3, 5-8 are clear-to-moderate coastal dives of one site
family; session 4 is the held-out dive: a turbid, green-brown harbour at dusk, lit mostly by
the lamps, with more marine snow and dark mud. The values are fixed presets (not drawn from
the seed) so that a session means the same water in every synthesised dataset.

Colours and coefficients are (R, G, B). Attenuation ``c`` is the beam attenuation in 1/m
(Jerlov coastal types are ~0.2-0.6 in red, ~0.1-0.3 in green/blue); ``backscatter`` is the
veiling light B_inf of an infinitely long path; ``turbidity`` scales the scattering of the
lamps' light back into the camera.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from ..errors import ConfigError
from ..sessions import ALL_SESSIONS

RGB = tuple[float, float, float]


@dataclass(frozen=True)
class SessionConditions:
    """Water, light and seabed of one session (see the module docstring for units)."""

    session: int
    description: str
    attenuation: RGB  # c, 1/m
    backscatter: RGB  # B_inf, linear radiance of the veiling light
    turbidity: float  # scale of lamp light scattered back into the camera
    ambient: RGB  # downwelling (sun) irradiance reaching the scene, linear
    lamp_power: float  # irradiance of each lamp at 1 m on axis, linear
    lamp_colour: RGB
    marine_snow: float  # particles per m^3
    sediment_albedo: RGB
    sediment_albedo_2: RGB  # second sediment colour (patches, ripple troughs)
    seabed_reflectivity: float  # acoustic: relative echo strength of the sediment
    exposure: float  # camera gain applied before the tone curve
    noise: float  # read noise, fraction of full scale

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


_CLEAR = dict(turbidity=1.0, lamp_colour=(1.0, 0.97, 0.92), marine_snow=1.2, noise=0.008)

# Acoustic echo strength of each dive's sediment, ordered as seafloor backscatter is in the
# field (gravel and shell > sand > muddy sand > mud: coarser grains scatter more; APL-UW
# high-frequency model, Jackson & Richardson 2007). Weaker sediment drops below the sonar's
# detection threshold at a shorter range on the grazing seabed, so the seabed band of a muddy
# dive is shorter; darker (finer, organic) sediment goes with a weaker echo, as it does at sea.
_SEDIMENT_ECHO = {"shell sand": 0.60, "sand and gravel": 0.62, "sand": 0.55, "white sand": 0.55,
                  "grey sand": 0.52, "muddy sand": 0.46, "mud": 0.42}

PRESETS: dict[int, SessionConditions] = {
    2: SessionConditions(
        2, "clear coastal, bright overcast, sand", attenuation=(0.42, 0.12, 0.14),
        backscatter=(0.0028, 0.0315, 0.0455), ambient=(0.24, 0.396, 0.432), lamp_power=4.0,
        sediment_albedo=(0.62, 0.58, 0.48), sediment_albedo_2=(0.52, 0.49, 0.40),
        exposure=1.5, seabed_reflectivity=_SEDIMENT_ECHO["sand"],
        **_CLEAR),
    3: SessionConditions(
        3, "coastal, sunny, shell sand", attenuation=(0.45, 0.13, 0.16),
        backscatter=(0.0035, 0.035, 0.042), ambient=(0.288, 0.48, 0.48), lamp_power=3.5,
        sediment_albedo=(0.70, 0.66, 0.55), sediment_albedo_2=(0.58, 0.55, 0.46),
        exposure=1.35, seabed_reflectivity=_SEDIMENT_ECHO["shell sand"],
        **_CLEAR),
    5: SessionConditions(
        5, "coastal, overcast, grey sand", attenuation=(0.48, 0.15, 0.17),
        backscatter=(0.0035, 0.0315, 0.0385), ambient=(0.192, 0.336, 0.384), lamp_power=4.5,
        sediment_albedo=(0.55, 0.54, 0.48), sediment_albedo_2=(0.45, 0.45, 0.40),
        exposure=1.65, seabed_reflectivity=_SEDIMENT_ECHO["grey sand"],
        **_CLEAR),
    6: SessionConditions(
        6, "clear, sunny, white sand", attenuation=(0.40, 0.11, 0.12),
        backscatter=(0.0028, 0.028, 0.049), ambient=(0.288, 0.456, 0.528), lamp_power=3.5,
        sediment_albedo=(0.74, 0.70, 0.60), sediment_albedo_2=(0.62, 0.59, 0.50),
        exposure=1.3, seabed_reflectivity=_SEDIMENT_ECHO["white sand"],
        **_CLEAR),
    7: SessionConditions(
        7, "coastal, moderate, muddy sand", attenuation=(0.50, 0.17, 0.20),
        backscatter=(0.0042, 0.035, 0.035), ambient=(0.168, 0.3, 0.3), lamp_power=5.0,
        sediment_albedo=(0.50, 0.47, 0.38), sediment_albedo_2=(0.41, 0.39, 0.32),
        exposure=1.8, seabed_reflectivity=_SEDIMENT_ECHO["muddy sand"],
        **_CLEAR),
    8: SessionConditions(
        8, "coastal, late afternoon, sand and gravel", attenuation=(0.46, 0.14, 0.17),
        backscatter=(0.0035, 0.028, 0.0385), ambient=(0.156, 0.264, 0.324), lamp_power=5.0,
        sediment_albedo=(0.58, 0.55, 0.47), sediment_albedo_2=(0.46, 0.45, 0.40),
        exposure=1.9, seabed_reflectivity=_SEDIMENT_ECHO["sand and gravel"],
        **_CLEAR),
    # Held-out dive: turbid green-brown harbour water at dusk. Dissolved organic matter
    # absorbs blue, so blue is attenuated most and green least; the veiling light is olive,
    # the sun contributes little, the lamps dominate and light up haze and marine snow.
    # Visibility stays at ~5-7 m so that the BEV range is still learnable.
    4: SessionConditions(
        4, "held-out: turbid green-brown harbour at dusk, lamps, dark mud",
        attenuation=(0.36, 0.22, 0.45), backscatter=(0.03, 0.045, 0.012), turbidity=1.8,
        ambient=(0.035, 0.05, 0.02), lamp_power=11.0, lamp_colour=(1.0, 0.92, 0.80),
        marine_snow=3.5, sediment_albedo=(0.42, 0.36, 0.28),
        sediment_albedo_2=(0.33, 0.29, 0.22), seabed_reflectivity=_SEDIMENT_ECHO["mud"],
        exposure=2.4, noise=0.014),
}


def conditions_for(session: int) -> SessionConditions:
    """The preset of ``session`` (2..8)."""
    try:
        return PRESETS[session]
    except KeyError:
        raise ConfigError(
            f"unknown session {session}; sessions are {', '.join(map(str, ALL_SESSIONS))}"
        ) from None
