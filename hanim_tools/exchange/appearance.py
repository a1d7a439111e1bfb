"""Appearance as the physically based formats take it (USD's UsdPreviewSurface, glTF's PBR material)."""

from __future__ import annotations

from typing import Any

import numpy as np

from hanim_tools import scene

__all__ = ["material_values"]


def material_values(node: scene.Node | None) -> dict[str, Any]:
    """The PBR values (UsdPreviewSurface and glTF alike) of an Appearance node's Material: diffuse,
    emissive and specular colours, opacity, a roughness from VRML's shininess; {} without one."""
    mat = node.get("material") if node is not None else None
    if mat is None or not isinstance(mat, scene.Node):
        return {}
    values = {
        "diffuseColor": tuple(mat.get("diffuseColor", (0.8, 0.8, 0.8))),
        "emissiveColor": tuple(mat.get("emissiveColor", (0.0, 0.0, 0.0))),
        "opacity": 1.0 - float(mat.get("transparency", 0.0)),
        # VRML shininess (0..1, 1 = sharp highlight) as a roughness.
        "roughness": float(np.clip(1.0 - float(mat.get("shininess", 0.2)), 0.0, 1.0)),
    }
    if mat.get("specularColor") is not None:
        values["specularColor"] = tuple(mat.get("specularColor"))
        values["useSpecularWorkflow"] = 1
    return values
