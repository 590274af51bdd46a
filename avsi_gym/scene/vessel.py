"""The vessel phantom's shell mesh: rings of vertices around the tube axis.

Ring 0 is clamped in the rigid mount; ring ``n_free_rings`` is the rim. Vertex
``(ring k, segment j)`` has index ``k * n_around + j`` and sits at azimuth
``2*pi*j/n_around`` from the vessel frame's +x axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from avsi_gym.scene.spec import VesselSpec


@dataclass(frozen=True)
class RimIrregularity:
    """A handmade latex rim is neither round nor flat: low-order lobes.

    ``radius_coeffs[m-2]`` and ``height_coeffs[m-2]`` are complex amplitudes of
    the m-lobed mode (m = 2, 3, 4), relative for the radius and in metres for
    the height. They fade linearly to zero at the mount.
    """

    radius_coeffs: tuple[complex, ...] = ()
    height_coeffs: tuple[complex, ...] = ()

    @staticmethod
    def sample(rng: np.random.Generator, radius_sigma: float, height_sigma: float) -> "RimIrregularity":
        def modes(sigma: float) -> tuple[complex, ...]:
            # Energy falls with lobe count like a slightly wrinkled elastic band.
            scale = sigma / np.sqrt(np.array([1.0, 2.0, 3.0]))
            re, im = rng.normal(size=3) * scale, rng.normal(size=3) * scale
            return tuple(complex(a, b) / np.sqrt(2.0) for a, b in zip(re, im))

        return RimIrregularity(modes(radius_sigma), modes(height_sigma))

    def at(self, azimuth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Relative radius change and height offset at the given azimuths."""
        d_radius = np.zeros_like(azimuth)
        d_height = np.zeros_like(azimuth)
        for m, (cr, ch) in enumerate(zip(self.radius_coeffs, self.height_coeffs), start=2):
            phase = np.exp(1j * m * azimuth)
            d_radius += np.real(cr * phase) * 2.0
            d_height += np.real(ch * phase) * 2.0
        return d_radius, d_height


@dataclass(frozen=True)
class VesselMesh:
    """Rest positions (vessel frame) and triangles of the shell."""

    spec: VesselSpec
    vertices: np.ndarray  # (n_rings * n_around, 3), metres, vessel frame
    triangles: np.ndarray  # (n_tri, 3) vertex indices, counter-clockwise seen from outside

    @property
    def n_rings(self) -> int:
        return self.spec.n_free_rings + 1

    @property
    def rim_ring(self) -> int:
        return self.spec.n_free_rings

    def index(self, ring: int, segment: int) -> int:
        return ring * self.spec.n_around + segment % self.spec.n_around

    def ring_indices(self, ring: int) -> np.ndarray:
        n = self.spec.n_around
        return np.arange(ring * n, (ring + 1) * n)

    def azimuths(self) -> np.ndarray:
        return 2.0 * np.pi * np.arange(self.spec.n_around) / self.spec.n_around

    def holder_segments(self) -> list[int]:
        """Segment of the rim vertex nearest each holder azimuth."""
        n = self.spec.n_around
        return [int(round(a / (2.0 * np.pi) * n)) % n for a in self.spec.holder_azimuths]

    def holder_vertex_groups(self) -> list[list[int]]:
        """For each holder, the vertices its jaws clamp (the rim and rings below)."""
        groups = []
        for seg in self.holder_segments():
            rings = range(self.rim_ring, self.rim_ring - self.spec.holder_depth, -1)
            groups.append([self.index(k, seg) for k in rings])
        return groups

    def mount_vertices(self) -> list[int]:
        return list(self.ring_indices(0))


def build_vessel_mesh(spec: VesselSpec, irregularity: RimIrregularity | None = None) -> VesselMesh:
    """Rings from the mount (z = -free_length) up to the rim (z = 0)."""
    azimuth = 2.0 * np.pi * np.arange(spec.n_around) / spec.n_around
    d_radius, d_height = (irregularity or RimIrregularity()).at(azimuth)
    rings = []
    for k in range(spec.n_free_rings + 1):
        fade = k / spec.n_free_rings  # irregularity is a property of the cut rim
        nominal = spec.rim_mid_radius if k == spec.n_free_rings else spec.mid_radius
        radius = nominal * (1.0 + fade * d_radius)
        z = -spec.free_length * (1.0 - fade) + fade * d_height
        rings.append(np.stack([radius * np.cos(azimuth), radius * np.sin(azimuth), z], axis=1))
    vertices = np.concatenate(rings, axis=0)

    n = spec.n_around
    tris = []
    for k in range(spec.n_free_rings):
        for j in range(n):
            a, b = k * n + j, k * n + (j + 1) % n
            c, d = (k + 1) * n + (j + 1) % n, (k + 1) * n + j
            # Counter-clockwise seen from outside the tube (outward normal).
            tris.append((a, b, c))
            tris.append((a, c, d))
    return VesselMesh(spec, vertices, np.asarray(tris, dtype=np.int64))
