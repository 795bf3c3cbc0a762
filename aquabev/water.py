"""Water augmentation (``data.water``): re-image a training frame through other, murkier water.

The simulator (``uscenes_tools.sim.render``) forms every pixel as

    L = albedo * (E_sun + E_lamps(d)) * exp(-c t) + B_inf * (1 - exp(-c t)) + lamp backscatter

with ``t`` the distance along the ray to the first surface, ``c`` the per-channel attenuation,
``B_inf`` the veiling light, and lamps whose light falls off with the inverse square of the
distance. Sessions differ in exactly these terms (``uscenes_tools.sim.water.PRESETS``): the
clear training dives have c = (0.40-0.50, 0.11-0.17, 0.12-0.20) / m, a blue-green veil, bright
ambient light and lamps of 3.5-5; held-out session 4 has c = (0.36, 0.22, 0.45) / m (0.1 more
in green, 0.3 more in blue), an olive veil ten times brighter, almost no ambient light, lamps of
11 and 1.8x the lamp backscatter. Where the image is then blind (the far range), a model
trained on clear water keeps trusting it.

``water_augment`` applies the *difference*: per image, a random extra attenuation per channel
over the ray's distance to a flat seabed below the camera (from the frame's own geometry, so it
follows the flip), a veil of a random colour that grows with that distance, a ratio of ambient
to lamp light with the lamps' inverse-square falloff (the far image goes dark), lamp
backscatter haze in the lit centre, marine snow, auto-exposure and read noise. Each image
draws a murkiness ``u`` in [0, 1] (a quarter of them 0: left as they are) times ``strength``;
at ``strength = 1`` the extra attenuation reaches 0.35 / m per channel, session 4's
difference from the clear dives (<= 0.31 / m), and the ambient light falls to 10 %. The
targets are untouched: the sonar saw the same world, the camera sees less of it, so the model
must learn what to answer where it sees nothing.

All of it runs on the batch's device in float32; ``images`` are ``(B, 3, H, W)`` in [0, 255].
"""

from __future__ import annotations

import torch

from .geometry import CameraGeometry, pinhole_inverse

GAMMA = 2.2  # the simulator's sRGB-like camera curve, inverted to work on (near) linear radiance
MAX_EXTRA_ATTENUATION = 0.35  # 1/m per channel at strength 1 and murkiness 1
# Rays that miss the seabed plane (above the horizon) end here: the BEV's range. A structure
# above the horizon is often nearer; the plane cannot know, so this stays short.
MAX_DISTANCE_M = 10.0
ALTITUDE_M = (1.0, 2.2)  # camera height above the assumed flat seabed (the ROV flies at 1.2-2.1 m)
CLEAN_FRACTION = 0.25  # images left as they are
# The BEV reference frame is the sonar's, pitched down by the rig's sonar_pitch_deg (USCenes:
# 15 deg, ``uscenes_tools.sim`` rig); the seabed is level in the vehicle's frame.
REFERENCE_PITCH_DEG = 15.0


def seabed_distance(geometry: CameraGeometry, size: tuple[int, int], altitude: torch.Tensor,
                    max_distance: float = MAX_DISTANCE_M, reference_pitch_deg: float = REFERENCE_PITCH_DEG
                    ) -> torch.Tensor:
    """``(B, 1, H, W)`` distance (m) along each pixel's ray to a level seabed ``altitude`` ``(B,)``
    metres below the camera, at most ``max_distance``. The reference frame (x forward, z up) is
    pitched down by ``reference_pitch_deg`` from the level.

    Pixel centres are integers (``aquabev.camera``); K is at the size ``size`` = (H, W)."""
    h, w = size
    dev = geometry.K.device
    v, u = torch.meshgrid(torch.arange(h, device=dev, dtype=torch.float32),
                          torch.arange(w, device=dev, dtype=torch.float32), indexing="ij")
    pixels = torch.stack([u, v, torch.ones_like(u)], dim=-1).reshape(1, -1, 3)  # (1, HW, 3)
    rays = pixels @ pinhole_inverse(geometry.K).transpose(1, 2)  # camera frame, (B, HW, 3)
    rays = rays @ geometry.T_ref_camera[:, :3, :3].transpose(1, 2)  # reference frame
    rays = rays / rays.norm(dim=-1, keepdim=True)
    pitch = torch.deg2rad(torch.tensor(reference_pitch_deg))
    down = (torch.sin(pitch) * rays[..., 0] - torch.cos(pitch) * rays[..., 2]).clamp(min=1e-6)
    t = (altitude.view(-1, 1) / down).clamp(max=max_distance)
    return t.view(-1, 1, h, w)


def water_augment(images: torch.Tensor, geometry: CameraGeometry, strength: float,
                  generator: torch.Generator) -> torch.Tensor:
    """Re-image each frame through random murkier water (module docstring); ``strength`` 0: off.

    The random numbers come from ``generator`` (on the CPU) whatever the device, so a seeded
    run draws the same water on every device."""
    if strength <= 0:
        return images
    b, _, h, w = images.shape
    dev = images.device

    def rand(*shape: int) -> torch.Tensor:
        return torch.rand(*shape, generator=generator).to(dev)

    murk = rand(b, 1, 1, 1) * (rand(b, 1, 1, 1) >= CLEAN_FRACTION).float() * strength
    altitude = ALTITUDE_M[0] + rand(b) * (ALTITUDE_M[1] - ALTITUDE_M[0])
    t = seabed_distance(geometry.to(dev), (h, w), altitude)
    linear = (images.float() / 255.0).clamp(0, 1) ** GAMMA
    mean_level = linear.mean(dim=(1, 2, 3), keepdim=True)

    # Attenuation: an extra c per channel (a random water colour), over the ray's distance.
    extra_c = murk * MAX_EXTRA_ATTENUATION * (0.2 + 0.8 * rand(b, 3, 1, 1))
    transmission = torch.exp(-extra_c * t)
    # Light: ambient (sun) down to 10 % of it; the rest from lamps falling off as 1 / d^2 beyond
    # a reference distance of 1-2 m (the lamps ride on the camera: d ~ t).
    ambient = 1.0 - 0.9 * murk * rand(b, 1, 1, 1)
    reference = 1.0 + rand(b, 1, 1, 1)
    lamps = (reference / t.clamp(min=0.3)).clamp(max=1.0) ** 2
    light = ambient + (1.0 - ambient) * lamps
    # Veil: the water's own colour, brighter the murkier, filling in what the signal loses.
    veil_colour = 0.2 + 0.8 * rand(b, 3, 1, 1)
    veil = veil_colour * mean_level * (0.5 + 2.0 * rand(b, 1, 1, 1)) * light.mean(dim=(2, 3), keepdim=True)
    # Lamp backscatter: a glow in the lit centre of the image, stronger in turbid water.
    rows = torch.linspace(-1.0, 1.0, h, device=dev).view(1, 1, h, 1)
    cols = torch.linspace(-1.0, 1.0, w, device=dev).view(1, 1, 1, w)
    glow = torch.exp(-(cols ** 2 + (rows - 0.2) ** 2) / 0.5) * murk * 0.3 * rand(b, 1, 1, 1) * mean_level
    out = linear * light * transmission + veil * (1.0 - transmission) + glow
    # Marine snow: sparse lamp-lit particles, more in murkier water.
    snow = (rand(b, 1, h, w) < murk * 0.002).float() * rand(b, 1, h, w) * mean_level * 3.0
    out = out + snow
    # Auto-exposure back to the frame's own mean level (x 0.7-1.3), then the camera curve and
    # read noise amplified by the gain.
    gain = mean_level * (0.7 + 0.6 * rand(b, 1, 1, 1)) / out.mean(dim=(1, 2, 3), keepdim=True).clamp(min=1e-6)
    gain = torch.where(murk > 0, gain, torch.ones_like(gain))
    out = 255.0 * (out * gain).clamp(0, 1) ** (1.0 / GAMMA)
    noise = torch.randn(images.shape, generator=generator).to(dev) * murk * 3.0 * rand(b, 1, 1, 1)
    mixed = (out + noise).clamp(0, 255)
    return torch.where(murk > 0, mixed, images.float())
