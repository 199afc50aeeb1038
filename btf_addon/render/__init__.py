"""Rendering support in pure numpy (seed §5): factor images for shaders, a reference renderer, env maps.

* ``factor_images`` — any compressed BTF (or a tiny raw one) written as OpenEXR
  images + ``factors.json`` that an OSL shader or a node group reconstructs, and
  a numpy emulation of exactly that reconstruction.
* ``reference`` — a direct-lighting renderer straight from the BTF, the truth
  the Blender renders are compared against.
* ``envmap`` — equirectangular environments in Blender's world convention:
  median-cut lights, spherical harmonics, per-light-direction binning.

Nothing here imports bpy.
"""
