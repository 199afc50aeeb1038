"""The OSL BTF material (Cycles CPU): exact reconstruction of the factor images, lit by the scene's lights.

OSL in Cycles can neither define closures nor see the scene's lights, so the
shader computes the reflected radiance itself and outputs it as
``emission()``:

    L = Σ_lights E_i · BTF(x, v, l_i) · V_i / π   (+ ambient · BTF(x, v, n))

with ``E_i`` the irradiance the light gives a surface facing it (units in
``shaders/scene.py``), ``V_i`` a ``trace()`` shadow ray and the BTF value
read from the factor images of ``btf_addon/render/factor_images.py`` exactly
as ``LoadedFactors.decode_points`` does: view and light each interpolated
over their 3 nearest measured directions (9 pairs) from the lookup images,
spatial factors bilinearly filtered (per corner for clustered methods).

Local frame: ``z`` = the shading normal ``N``, ``x`` = the UV tangent (a
Tangent node on the UV map) made orthogonal to it, ``y = z × x``; the view is
Cycles' ``I``, which points from ``P`` towards the viewer. Shadow rays start
1e-5 (relative) off the geometric normal and, near the shadow terminator of a
smooth-shaded mesh, on the smooth surface above the flat triangle, as Cycles
offsets its own shadow rays there (``btf_shadow_origin``; without it the
terminator is stair-stepped along the facets). Shared, unclustered spatial
factors (FMF, DFMF) are MIP-filtered by the ray footprint (``mip``, on by
default: OIIO's automatic MIP chain of the level-0 file, the same 2×2 box
levels as the factor images' own). Clustered, per-view and per-pair factors,
which OIIO cannot filter (per-corner clusters, atlas tiles), read the factor
images' own MIP level nearest to the ray footprint (the longer UV derivative in
level-0 texels, log2, rounded) with the layout's per-corner bilinear filter
there: ``LoadedFactors.decode_points(level=…)`` is its emulation. With a coverage ID map in the
factor folder (``factors.json`` ``coverage``, ``btf_addon/render/coverage_images.py``) the 4 taps
are those of the map's output grid, each fetched through the map (Closest; for Wang coverage the
cell's tile from the integer hash, generated here as integer OSL) to its source texel, then the
factors there: a blend per corner for every layout, and the MIP level from the footprint in
output texels. The tap and spatial code is written once; the level only picks each texture call's
file (OSL JITs the shader at every render, and a copy per level tripled that: ``level_dispatch``).
Tap 0's map fetch also gives the map's B, a bitmask whose bit L says that the level-L 2×2 block there
reads a translated block of the factors' level L: where the footprint's level's bit is set the other 3
taps follow from tap 0 unfetched and each group takes one bilinear fetch (``level_hint``; False: bit 0 at
level 0 only, the earlier shader, for the benchmark).
For a Wang map B's bits on a tile's east / south border block say it is a translation for every tile the
neighbouring cell may hold (:func:`wang_border_hints`, written into B by the atlas writer), so those take
the one-fetch path too; for a map attached before B carried them the generator reads the atlas and bakes
a table (a shader parameter) of the border bits its B lacks (none for a newer map: no table), and taps
inside tap 0's cell read the atlas beside it without hashing (``wang_border``). Off a translation the
taps' spatial reads go along two lines (rows or columns): a contiguous pair is one fetch, so a block takes
2, 3 or 4 fetches per group (``three_fetch``; False: 2 or 4, the earlier shader, for the benchmark).
Where the map has a frame angle (``coverage.frame_rotation``) the alpha of tap 0's map fetch is α and
the tangent frame turns by it (x' = cos α·T + sin α·B) before the view and light lookups; without the
flag no α code is written.

The source is *generated* (:func:`generate_source`): the layout constants of
the manifest are baked in, and there is exactly one code block per scene
light (a light the scene does not have costs nothing); the light parameters
are input sockets driven by ``shaders/lights.py``. The environment (a world
HDRI, or a plain world colour as a uniform one) is a table of median-cut directional lights from
``btf_addon/render/envmap.py``; each shading sample draws ``env_samples`` of
them at random (a hash of the jittered hit point), weighted by their count,
so its cost does not grow with the number of directions. The script is
INTERNAL (a text datablock), so a saved .blend carries it; the factor images
are read by OIIO straight from their folder (paths in the node's string inputs:
linear data, no colour management). A saved .blend holds those paths relative
(``//…``, which Cycles resolves) and an image datablock per file, which BAT and
Blender's own path tools follow (``shaders/farm.py``); a file input that names no
file renders magenta with one log line (:func:`_missing_file_check`).
"""
from __future__ import annotations

# the package's names, as when it was one module (callers and tests use them as nodegroups.X)
from .wang import (  # noqa: F401
    read_wang_tiles,
    wang_border_bits_in_b)
from .source import (  # noqa: F401
    DEFAULT_OPTIONS,
    LEVEL_DISPATCH,
    NODE_FLAG,
    OPTIONS_PROP,
    SHADER_NAME,
    _Gen,
    _HELPERS,
    _light_block,
    _light_params,
    _missing_file_check,
    _rgba,
    _taps_prologue,
    _translated_taps,
    generate_source,
    options)
from .env import (  # noqa: F401
    CONSTANT_ENV_SIZE,
    ENV_KEY_PROP,
    _DIGESTS,
    _env_key,
    _stamp,
    env_stale,
    env_table,
    env_table_constant,
    sync_environment,
    write_env_table)
from .node import (  # noqa: F401
    EEVEE_NODE,
    EEVEE_PROP,
    _ensure_oslquery,
    _file_inputs,
    _install_light_hooks,
    _manifest,
    add_eevee_output,
    build_osl_material,
    eevee_factor_dir,
    compile_node,
    realtime_reason,
    regenerate)
