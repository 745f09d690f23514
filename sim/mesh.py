"""Triangle meshes as the simulator passes them between house, furniture and renderer.

Units are metres; object-local frames are z-up with the object's footprint centred on the origin
and its base at z = 0 (see ``storage/conventions.py`` for the world frame).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Material", "Mesh", "MeshPart", "SceneObject"]


@dataclass
class Material:
    """Diffuse colour and an optional texture (RGB uint8, (H, W, 3), row 0 = v=1 top)."""

    color: tuple[float, float, float] = (0.8, 0.8, 0.8)
    texture: np.ndarray | None = None
    name: str = ""


@dataclass
class MeshPart:
    """Unindexed triangles sharing one material.

    positions: (N, 3) float32, N a multiple of 3; normals: (N, 3) float32; uvs: (N, 2) float32.
    """

    positions: np.ndarray
    normals: np.ndarray
    uvs: np.ndarray
    material: Material = field(default_factory=Material)

    @property
    def triangles(self) -> int:
        return len(self.positions) // 3


@dataclass
class Mesh:
    parts: list[MeshPart]

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(min xyz, max xyz) over all parts."""
        allp = np.concatenate([p.positions for p in self.parts])
        return allp.min(axis=0), allp.max(axis=0)

    @property
    def triangles(self) -> int:
        return sum(p.triangles for p in self.parts)

    def varied(
        self, scale: tuple[float, float, float], gains: tuple[float, float, float]
    ) -> Mesh:  # fmt: skip
        """A new mesh stretched by ``scale`` along its local x, y and z (normals transformed
        as normals: divided by the scale, made unit again) whose materials' colours and
        textures are multiplied by ``gains`` per channel (clipped); ``self`` is unchanged."""
        s = np.asarray(scale, np.float32)
        g = np.asarray(gains, np.float32)
        parts = []
        for p in self.parts:
            n = p.normals / s
            n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
            m = p.material
            color = tuple(float(c) for c in np.clip(np.asarray(m.color) * g, 0.0, 1.0))
            tex = None
            if m.texture is not None:
                tex = np.clip(m.texture.astype(np.float32) * g, 0, 255).round().astype(np.uint8)
            parts.append(MeshPart((p.positions * s).astype(np.float32), n.astype(np.float32),
                                  p.uvs, Material(color, tex, m.name)))  # fmt: skip
        return Mesh(parts)


@dataclass
class SceneObject:
    """A mesh placed in the world.

    transform: (4, 4) float64 local-to-world. instance_id: 0 for structure (walls, floors), else the
    furniture instance (1..65535). category: class id from ``storage.conventions`` (0 = void).
    ``top_down`` False keeps the object out of the ground-truth top-down map (ceilings).
    """

    mesh: Mesh
    transform: np.ndarray
    instance_id: int = 0
    category: int = 0
    top_down: bool = True
    name: str = ""
