"""The predictive check in ``btf report`` (seed §6.2): for a BTF baked from a Blender tile, every compressed
form against Cycles renders of the tiled geometry at (view, light) pairs that were not baked.

When it runs: the input is a ``btf bake`` output whose manifest names a scene file that exists and its
object, or ``btf report --validate SCENE.blend`` names the scene (the object from the manifest or
``--validate-object``). Otherwise nothing is rendered and the report costs what it did (``plan`` returns
None before anything is imported or started). ``--no-validate`` turns it off.

The truth is rendered once before the runs (:func:`btf_addon.capture.bake.render_truth`, into
``<report>/validate/truth``); each run's compressed form is checked right after its own evaluation
(:meth:`Validation.check`), so no compressed form is kept longer than the run. Rows: per form and class
(measured / unmeasured pairs) the median and max of the spatial-mean error, the per-texel relative RMSE
and the ΔE2000 mean (:func:`btf_addon.capture.bake.pair_errors`); the input table itself (interpolated
between its measured directions) is the first row, ``interpolated``.
"""
from __future__ import annotations

import os

from ..errors import BTFError

SUBDIR = "validate"
BASE_NAME = "interpolated"


def plan(btf, scene=None, obj=None, enabled=True):
    """``(scene, object)`` to validate ``btf`` against, or None (nothing to validate: the report is unchanged).

    ``scene``: ``--validate SCENE.blend`` (must exist); None: the scene a bake recorded, when the file is
    still there. ``obj``: the tile's name, default the baked one."""
    if not enabled:
        return None
    meta = getattr(btf, "meta", {}) or {}
    if scene is not None:
        if not os.path.isfile(scene):
            raise BTFError("--validate: scene file not found", scene)
        obj = obj or meta.get("object")
        if not obj:
            raise BTFError("--validate: the BTF's manifest names no tile object: give --validate-object", scene)
        return scene, obj
    if meta.get("source") != "cycles bake":
        return None
    s, o = meta.get("scene"), obj or meta.get("object")
    if not s or not o or not os.path.isfile(s):
        return None
    return s, o


class Validation:
    """The truth renders of one report and the rows of every form checked against them."""

    def __init__(self, btf, scene, obj, out_dir, n_unmeasured=4, n_measured=2, samples=None, log=None):
        from ..capture import bake as B
        self.folder = os.path.join(out_dir, SUBDIR)
        self.scene, self.obj = os.path.abspath(scene), obj
        if log:
            log(f"validate: rendering the truth of {obj!r} in {scene} with Cycles "
                f"({n_unmeasured} unmeasured + {n_measured} measured directions per side)")
        self.truth, self.mv, self.ml, self.res = B.render_truth(btf, scene, obj, self.folder, n_unmeasured,
                                                                n_measured, samples)
        self.rows = B.validate_sources([(BASE_NAME, btf)], self.truth, self.mv, self.ml)

    def check(self, spec, comp):
        """Rows of compressed form ``comp`` (named ``spec``); returns its summary rows (measured, unmeasured)."""
        from ..capture import bake as B
        # the measured directions are the first source's: a compressed form keeps the input's
        rows = B.validate_sources([(spec, comp)], self.truth, self.mv, self.ml)
        self.rows += rows
        return B.summarize(rows)

    def summary(self):
        from ..capture import bake as B
        return B.summarize(self.rows)

    def write(self):
        """``validate/validate.json`` and ``validate/validate.png``; returns the dict the report keeps."""
        import json
        from ..capture import bake as B
        from ..fileio.imageio import atomic_path
        png = B.plot_validation(self.rows, os.path.join(self.folder, "validate.png"))
        d = {"scene": self.scene, "object": self.obj, "truth": os.path.abspath(self.res["out"]),
             "truth_samples": self.res["samples_per_image"], "truth_bake_s": self.res["bake_s"],
             "summary": self.summary(), "plot": os.path.relpath(png, os.path.dirname(self.folder))}
        with atomic_path(os.path.join(self.folder, "validate.json")) as tmp:
            with open(tmp, "w") as f:
                json.dump(dict(d, rows=self.rows), f, indent=1)
        return d


def markdown(v):
    """The report.md section of :meth:`Validation.write`'s dict."""
    lines = ["\n## Predictive check against Cycles (seed §6.2)\n",
             f"The tile {v['object']!r} of {v['scene']} rendered by Cycles at pairs that were not baked "
             f"({v['truth_samples']} samples per image, {v['truth_bake_s']:.0f} s); `{BASE_NAME}` is the input "
             "table interpolated between its measured directions. Spatial-mean error, per-texel relative RMSE "
             f"and ΔE2000 mean (tone-mapped), median / max over the pairs. Plot: [{v['plot']}]({v['plot']}).\n",
             "| form | pairs | n | mean error median | max | texel rRMSE median | max | ΔE2000 median | max |",
             "|---|---|---|---|---|---|---|---|---|"]
    for d in v["summary"]:
        lines.append(f"| {d['source']} | {d['pairs']} | {d['n']} | {100 * d['mean_rel_median']:.2f} % | "
                     f"{100 * d['mean_rel_max']:.2f} % | {100 * d['texel_rel_rmse_median']:.2f} % | "
                     f"{100 * d['texel_rel_rmse_max']:.2f} % | {d['delta_e2000_mean_median']:.2f} | "
                     f"{d['delta_e2000_mean_max']:.2f} |")
    return "\n".join(lines) + "\n"
