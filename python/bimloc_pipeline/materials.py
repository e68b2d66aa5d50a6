"""Procedural surface materials for Cycles, one family per kind of building surface.

ORB needs visible, non-repetitive texture, and real buildings have it: plaster has trowel marks
and stains, floors have planks, ceilings have acoustic tiles, doors have wood grain. Every
material here is the IFC style's diffuse colour modulated by 3D noise, Voronoi and brick
patterns (no UVs needed: IFC meshes have none).

The patterns are band-limited: no detail finer than about 3 cm (:data:`MAX_FREQUENCY`). A
pixel of a 320x240 keyframe covers 1 cm of a wall 3 m away; detail finer than a few pixels
aliases, and aliasing differs between two renderers (or two sample counts) of the same
surface, so features on it never repeat between a keyframe and a photo. What ORB can match
is the detail both see: centimetres to decimetres, stains and patches rather than grain.

Two object properties make elements differ:

* ``bimloc_seed`` (float) shifts the pattern, so two walls never show the same texture;
* ``bimloc_tint`` (RGB) multiplies the colour, so two walls of one style differ slightly.

Both are set from a seeded generator by :mod:`bimloc_pipeline.render`, so renders repeat.
"""

from __future__ import annotations

#: IFC classes -> surface family.
FAMILY_BY_CLASS = {
    "IfcWall": "plaster",
    "IfcWallStandardCase": "plaster",
    "IfcCurtainWall": "plaster",
    "IfcSlab": "slab",
    "IfcRoof": "slab",
    "IfcCovering": "ceiling",
    "IfcDoor": "wood",
    "IfcStair": "concrete",
    "IfcStairFlight": "concrete",
    "IfcRamp": "concrete",
    "IfcColumn": "concrete",
    "IfcBeam": "wood",
    "IfcMember": "wood",
    "IfcRailing": "metal",
    "IfcWindow": "paint",
    "IfcFurnishingElement": "laminate",
    "IfcFurniture": "laminate",
}

#: Highest spatial frequency of any pattern, cycles per metre (scale x 2^detail of a noise).
MAX_FREQUENCY = 32.0

FAMILIES = ("plaster", "slab", "ceiling", "wood", "concrete", "metal", "paint", "laminate", "glass")


def family_for(ifc_class: str, is_glass: bool) -> str:
    if is_glass:
        return "glass"
    return FAMILY_BY_CLASS.get(ifc_class, "concrete")


class _Builder:
    """Small helper around a node tree: create nodes, link sockets by name or index."""

    def __init__(self, material):
        material.use_nodes = True
        self.tree = material.node_tree
        self.nodes = self.tree.nodes
        self.nodes.clear()

    def node(self, kind: str, **props):
        n = self.nodes.new(kind)
        for k, v in props.items():
            setattr(n, k, v)
        return n

    def link(self, out, inp):
        self.tree.links.new(out, inp)

    def set(self, node, name, value):
        node.inputs[name].default_value = value

    def math(self, op: str, a, b=None, clamp: bool = False):
        n = self.node("ShaderNodeMath", operation=op, use_clamp=clamp)
        for i, v in enumerate((a, b)):
            if v is None:
                continue
            if isinstance(v, int | float):
                n.inputs[i].default_value = float(v)
            else:
                self.link(v, n.inputs[i])
        return n.outputs[0]

    def noise(
        self, vector, scale: float, detail: float = 4.0, roughness: float = 0.55, distortion: float = 0.0
    ):
        assert scale * 2.0**detail <= MAX_FREQUENCY, (scale, detail)
        n = self.node("ShaderNodeTexNoise")
        self.link(vector, n.inputs["Vector"])
        self.set(n, "Scale", scale)
        self.set(n, "Detail", detail)
        self.set(n, "Roughness", roughness)
        self.set(n, "Distortion", distortion)
        return n.outputs["Fac"]

    def voronoi(self, vector, scale: float, feature: str = "F1"):
        assert scale <= MAX_FREQUENCY, scale
        n = self.node("ShaderNodeTexVoronoi", feature=feature)
        self.link(vector, n.inputs["Vector"])
        self.set(n, "Scale", scale)
        return n

    def brick(self, vector, scale: float, mortar: float, width: float, height: float, offset: float):
        n = self.node("ShaderNodeTexBrick", offset=offset, offset_frequency=2, squash=1.0, squash_frequency=2)
        self.link(vector, n.inputs["Vector"])
        self.set(n, "Scale", scale)
        self.set(n, "Mortar Size", mortar)
        self.set(n, "Brick Width", width)
        self.set(n, "Row Height", height)
        self.set(n, "Color1", (1.0, 1.0, 1.0, 1.0))
        self.set(n, "Color2", (0.6, 0.6, 0.6, 1.0))
        self.set(n, "Mortar", (0.25, 0.25, 0.25, 1.0))
        return n

    def remap(self, value, lo: float, hi: float):
        """``lo + (hi - lo) * value``."""
        return self.math("ADD", self.math("MULTIPLY", value, hi - lo), lo)

    def mix_float(self, fac, a, b):
        """``a + fac * (b - a)`` for float sockets or numbers."""
        diff = self.math("SUBTRACT", b, a)
        return self.math("ADD", self.math("MULTIPLY", fac, diff), a)


def build_material(
    bpy,
    name: str,
    family: str,
    base_color: tuple[float, float, float],
    transparency: float = 0.0,
    unlit: bool = False,
):
    """A Cycles material of ``family`` around the IFC style's ``base_color``.

    ``unlit`` replaces the BSDF by an emission of the textured colour, shaded by a fixed
    function of the surface normal (a key light from above-left and an ambient term). It has
    no sampling noise at all, so one sample per pixel plus anti-aliasing shows the texture
    sharply: that is what keyframes need, at a tenth of the cost of path tracing.
    """
    mat = bpy.data.materials.new(name)
    mat.diffuse_color = (*base_color, 1.0)
    b = _Builder(mat)
    out = b.node("ShaderNodeOutputMaterial")
    if family == "glass" and unlit:
        clear = b.node("ShaderNodeBsdfTransparent")
        tinted = b.node("ShaderNodeEmission")
        b.set(tinted, "Color", (*base_color, 1.0))
        mix = b.node("ShaderNodeMixShader")
        b.set(mix, "Fac", 0.2)
        b.link(clear.outputs[0], mix.inputs[1])
        b.link(tinted.outputs[0], mix.inputs[2])
        b.link(mix.outputs[0], out.inputs["Surface"])
        return mat
    if family == "glass":
        glass = b.node("ShaderNodeBsdfPrincipled")
        b.set(glass, "Base Color", (*base_color, 1.0))
        b.set(glass, "Roughness", 0.05)
        b.set(glass, "Alpha", max(0.02, 1.0 - transparency))
        b.link(glass.outputs[0], out.inputs["Surface"])
        return mat

    coord = b.node("ShaderNodeTexCoord").outputs["Object"]
    seed = b.node("ShaderNodeAttribute", attribute_type="OBJECT", attribute_name="bimloc_seed").outputs["Fac"]
    tint = b.node("ShaderNodeAttribute", attribute_type="OBJECT", attribute_name="bimloc_tint").outputs[
        "Color"
    ]
    # Shift the pattern per element: coordinates + seed * (17.3, 31.7, 11.9).
    shift = b.node("ShaderNodeVectorMath", operation="MULTIPLY")
    b.link(seed, shift.inputs[0])
    shift.inputs[1].default_value = (17.3, 31.7, 11.9)
    vec_node = b.node("ShaderNodeVectorMath", operation="ADD")
    b.link(coord, vec_node.inputs[0])
    b.link(shift.outputs[0], vec_node.inputs[1])
    vec = vec_node.outputs[0]

    geo = b.node("ShaderNodeNewGeometry")
    sep_n = b.node("ShaderNodeSeparateXYZ")
    b.link(geo.outputs["Normal"], sep_n.inputs[0])
    horizontal = b.math("GREATER_THAN", b.math("ABSOLUTE", sep_n.outputs["Z"]), 0.7)

    roughness: object = 0.8
    bump_height = 0.0
    bump_src = None
    if family == "plaster":
        # Trowelled plaster: mottling, cloudy blotches and patch edges.
        mottle = b.noise(vec, 8.0, 2.0, 0.6)
        blotch = b.noise(vec, 2.2, 3.0, 0.6)
        patches = b.voronoi(vec, 6.0).outputs["Color"]
        patch = b.node("ShaderNodeRGBToBW")
        b.link(patches, patch.inputs[0])
        value = b.math("ADD", b.remap(mottle, 0.75, 1.1), b.remap(blotch, -0.15, 0.15))
        value = b.math("ADD", value, b.remap(patch.outputs[0], -0.45, 0.45))
        bump_src, bump_height = mottle, 0.15
    elif family == "slab":
        # Floors (seen from above) get planks, ceilings (below) acoustic tiles, edges concrete.
        sep_i = b.node("ShaderNodeSeparateXYZ")
        b.link(geo.outputs["Incoming"], sep_i.inputs[0])
        from_above = b.math("GREATER_THAN", sep_i.outputs["Z"], 0.0)
        planks = b.brick(vec, 1.0, 0.01, 1.2, 0.16, 0.37)
        grain = b.noise(vec, 8.0, 2.0, 0.6, 1.5)
        floor = b.math("MULTIPLY", b.remap(planks.outputs["Fac"], 0.7, 1.05), b.remap(grain, 0.75, 1.2))
        tiles = b.brick(vec, 1.0, 0.012, 0.625, 0.625, 0.0)
        speckle = b.noise(vec, 8.0, 2.0, 0.6)
        ceiling = b.math("MULTIPLY", b.remap(tiles.outputs["Fac"], 0.75, 1.15), b.remap(speckle, 0.8, 1.15))
        concrete = b.remap(b.noise(vec, 6.0, 2.0, 0.6), 0.72, 1.22)
        flat = b.mix_float(from_above, ceiling, floor)
        value = b.mix_float(horizontal, concrete, flat)
        bump_src, bump_height = speckle, 0.2
        roughness = b.mix_float(from_above, 0.9, 0.45)
    elif family == "ceiling":
        tiles = b.brick(vec, 1.0, 0.012, 0.625, 0.625, 0.0)
        speckle = b.noise(vec, 8.0, 2.0, 0.6)
        value = b.math("MULTIPLY", b.remap(tiles.outputs["Fac"], 0.75, 1.15), b.remap(speckle, 0.8, 1.15))
        bump_src, bump_height = speckle, 0.2
    elif family == "wood":
        wave = b.node("ShaderNodeTexWave", wave_type="BANDS", bands_direction="Z")
        b.link(vec, wave.inputs["Vector"])
        b.set(wave, "Scale", 6.0)
        b.set(wave, "Distortion", 9.0)
        b.set(wave, "Detail", 1.0)
        knots = b.noise(vec, 8.0, 2.0, 0.6)
        value = b.math("MULTIPLY", b.remap(wave.outputs["Fac"], 0.75, 1.15), b.remap(knots, 0.85, 1.12))
        roughness, bump_src, bump_height = 0.5, knots, 0.1
    elif family == "concrete":
        base = b.noise(vec, 4.0, 3.0, 0.6)
        pores = b.voronoi(vec, 14.0).outputs["Distance"]
        value = b.math("MULTIPLY", b.remap(base, 0.72, 1.22), b.remap(pores, 0.85, 1.08))
        bump_src, bump_height = pores, 0.3
    elif family == "metal":
        value = b.remap(b.noise(vec, 8.0, 2.0, 0.5), 0.82, 1.12)
        roughness = 0.35
    elif family == "laminate":
        value = b.remap(b.noise(vec, 8.0, 2.0, 0.6, 0.5), 0.78, 1.15)
        roughness = 0.4
    else:  # paint
        value = b.remap(b.noise(vec, 8.0, 2.0, 0.5), 0.82, 1.12)
        roughness = 0.5

    color = b.node("ShaderNodeVectorMath", operation="MULTIPLY")
    color.inputs[0].default_value = base_color
    b.link(tint, color.inputs[1])
    shaded = b.node("ShaderNodeVectorMath", operation="SCALE")
    b.link(color.outputs[0], shaded.inputs[0])
    b.link(value, shaded.inputs["Scale"])

    if unlit:
        key = b.node("ShaderNodeVectorMath", operation="DOT_PRODUCT")
        b.link(geo.outputs["Normal"], key.inputs[0])
        key.inputs[1].default_value = (0.42, 0.64, 0.64)
        light = b.remap(b.math("ABSOLUTE", key.outputs["Value"]), 0.5, 0.95)
        lit = b.node("ShaderNodeVectorMath", operation="SCALE")
        b.link(shaded.outputs[0], lit.inputs[0])
        b.link(light, lit.inputs["Scale"])
        emit = b.node("ShaderNodeEmission")
        b.link(lit.outputs[0], emit.inputs["Color"])
        b.set(emit, "Strength", 1.0)
        b.link(emit.outputs[0], out.inputs["Surface"])
        return mat

    bsdf = b.node("ShaderNodeBsdfPrincipled")
    b.link(shaded.outputs[0], bsdf.inputs["Base Color"])
    if isinstance(roughness, float):
        b.set(bsdf, "Roughness", roughness)
    else:
        b.link(roughness, bsdf.inputs["Roughness"])
    if bump_src is not None and bump_height > 0:
        bump = b.node("ShaderNodeBump")
        b.set(bump, "Strength", bump_height)
        b.set(bump, "Distance", 0.002)
        b.link(bump_src, bump.inputs["Height"])
        b.link(bump.outputs["Normal"], bsdf.inputs["Normal"])
    b.link(bsdf.outputs[0], out.inputs["Surface"])
    return mat
