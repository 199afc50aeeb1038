"""Cycles/EEVEE node groups that reconstruct a BTF, built from Python (no .blend assets).

Two groups (seed §5.3–5.4):

``build_realtime_material(name, factor_dir, max_lights=4)``
    Direct evaluation of factor images (``btf_addon.render.factor_images`` layout, computing
    exactly what ``LoadedFactors.decode_points`` computes at MIP level 0) for up to
    ``max_lights`` scene lights, no shadows, output through an Emission shader: the EEVEE
    preview path. Local view and light directions come from the Geometry and Tangent
    nodes; the hemi-octahedral lookup images (Closest) give the 3 nearest views and lights
    and their weights; the angular texels of the 9 (view, light) pairs of each light are
    fetched (Closest) and combined with the spatial factors. Handled: set modes "shared"
    (FMF, tensor, DFMF, Bonn FMF/DFMF, PCMF) and "view" (PVMF: one atlas tile per view,
    fetched Closest and filtered bilinearly in the group with periodic wrap inside the
    tile), with or without clusters (PCMF: the exact "bilinear-per-corner" filter — the
    whole reconstruction at each of the 4 taps with that tap's cluster id from
    ``cluster.exr``, blended with the bilinear weights), and every colour model: "rgb" and
    "linear" commute with the blend (``Σ_j G_j · Σ_pairs w·A_j``, the FMF fast path, G
    filtered by Blender: Linear, Repeat); "ylog-ratio" (Bonn DFMF model 11) and "exp" are
    applied to each measured pair before the 9-pair blend. Refused with a BTFError naming
    the folder: the raw table (set mode "pair", one spatial set per measured image) and
    non-RGB factors — the OSL path takes both. Lights reach the group through the
    ``L{i}_*`` input sockets that ``shaders.lights.wire_lights`` drives from the scene (sun
    and point lights; a spot or area light is lit as a point light at its position).

    Built as nested groups (pair ⊂ block = one light at one corner ⊂ outer group), so it
    builds in about a second whatever the model; ``_Tree.fetch`` documents how the fetches
    are ordered to keep Cycles' 255-float SVM stack small (peak 60–140 floats with 4 lights
    for the models below, measured from Cycles' compile report; before, the FMF group ran
    out of stack — and rendered black — with 4 lights in the scene).

``build_closure_material(name, closure_dir)``
    The native-closure BTF (``btf_addon.compress.closurefit``): the parameter atlases of
    the 3 nearest measured views (view lookup image) are interpolated and feed one
    Diffuse BSDF and one GGX Glossy BSDF with a shared shading normal, so Blender
    lights it natively (every light, shadows, world, GI) in Cycles and EEVEE. One group per
    engine (material outputs targeted Cycles / EEVEE): EEVEE's Linear image lookups are
    MIP-mapped by screen-space derivatives, which jump across atlas tiles where neighbouring
    pixels use different views, so its group filters the atlases itself from Closest lookups.
    Cycles' bump-map correction is off on the material (the fitted normals are the model).

Coverage (``factors.json`` / ``closure.json`` ``coverage``, ``btf_addon/render/coverage_images.py``):
both groups then take the 4 bilinear taps of the ID map's output grid, fetch each through the map
(Closest; a Wang map's tile from its cell table) and read the factors / parameter atlases Closest at
the 4 source texels, blended per corner (level 0, as without a map). In Cycles a shading point whose
top-left tap has the map's B hint (a translated 2×2 source block) takes a fast branch instead: one
map fetch, then the factors as without a map at the source position (a Mix Shader on B; Cycles' SVM
skips the input a factor of exactly 0 or 1 does not select). The closure group with stochastic views
also reads one corner per sample where B = 0 (its expectation is the per-corner blend), and so does the
real-time group built with ``corners="stochastic"`` (linear colour and clustered models; default "blend":
noise-free, the 4 mapped corners); with blended
views, a Wang map's B = 0 points inside a cell read their other corners as atlas neighbours (a nested
branch). With ``frame_rotation`` the local frame is turned by the map's α at that tap.

Factor and parameter images are loaded as data (Non-Color, alpha Channel Packed);
index and lookup images use Closest interpolation. In Cycles render the groups with
the SVM shading system: with OSL on, Cycles sends image nodes through OIIO, which
MIP-filters even Closest lookups and so blends neighbouring view indices.

Measured (tests/test_nodegroups.py, 8² texels, 16² px, orbit camera): the closure group in
Cycles is 0.1 % (top-ortho) / 0.03 % (orbit) relative RMSE from ``ClosureFit.eval_points``,
in EEVEE 6 %; on a sphere on a floor (tests/test_sphere_renders.py) 0.1–0.2 % in Cycles, 1.7 % in EEVEE. The real-time group in Cycles (a sun and a point light) against
``LoadedFactors.decode_points``: FMF 0.05 %, PCMF 0.05 %, PVMF 0.04 %, view sets with
clusters 0.08 %, DFMF (ylog-ratio) 0.04 %, log-RGB ("exp") 0.04 %; in EEVEE (one sun)
FMF 2.1 % (GPU bilinear filtering of the spatial factors), PCMF 0.04 % (Closest fetches,
weights computed in the group; PVMF likewise 0.03 %, DFMF 2.0 %, exp 1.7 % measured by hand).
Against the uncompressed BTF each is its compression error (FMF-4 1.0 %, PCMF 0.7 %,
PVMF-3 0.9 %, DFMF 3/2/2 4.8 %, log-FMF-4 4.8 %) + ≤ 0.01 %.
"""
from __future__ import annotations

# the package's names, as when it was one module (callers and tests use them as nodegroups.X)
from .tree import (  # noqa: F401
    DIR_PROP,
    PATH_PROP,
    _Tree,
    _branch,
    _color,
    _engine_output,
    _exp80,
    _fresh_material,
    _instance,
    _local_frame,
    _lookup,
    _matrix,
    _mix_vec,
    _new_group,
    _octa_uv,
    _set_output,
    _sub_group,
    _to_local,
    _vmadd,
    load_data_image)
from .coverage import (  # noqa: F401
    WANG_DIRECT_CELL_MAX_TILE,
    _bilinear_closest,
    _cover_lookup,
    _cover_lookup_vec,
    _grid_taps,
    _grid_vec,
    _has_coverage,
    _imod,
    _level0_hint,
    _next_texel,
    _rotate_frame,
    _texel_centre_uv,
    _wang_inside,
    _wang_neighbours)
from .closures import (  # noqa: F401
    CLOSURE_FILTERS,
    GROUP_VIEWS,
    NUMPY_VIEWS,
    _closure_cover_offsets,
    check_group_views,
    build_closure_group,
    build_closure_material,
    ensure_closure_dir)
from .world import (  # noqa: F401
    TRANSFER_IMAGE_PROP,
    WORLD_AO_DISTANCE,
    WORLD_AO_SAMPLES,
    transfer_image)
from .realtime import (  # noqa: F401
    LIGHT_KINDS,
    LIGHT_KIND_OF,
    REALTIME_COLORS,
    REALTIME_CORNERS,
    REALTIME_SET_MODES,
    SVM_STACK_FLOATS,
    SVM_STACK_SAFE,
    _Realtime,
    _color_post,
    _color_pre,
    _factor_manifest,
    _light_dir_att,
    _scalars,
    _zero_angular,
    build_realtime_group,
    build_realtime_material,
    realtime_light_kinds,
    svm_stack_estimate)
