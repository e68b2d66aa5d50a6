"""bimloc's offline pipeline: from an IFC building to a rendered keyframe dataset (format v1).

Stages, one module each, each with one entry function and a CLI subcommand:

1. :mod:`bimloc_pipeline.rooms` -- storeys and IfcSpace rooms -> ``spaces.json``
2. :mod:`bimloc_pipeline.viewpoints` -- camera poses along an inspection path -> ``poses.csv``
3. :mod:`bimloc_pipeline.render` -- Blender scene, RGB / planar depth / semantic images
4. :mod:`bimloc_pipeline.queries` -- photo-like evaluation views off the path
5. :mod:`bimloc_pipeline.dataset` -- ``manifest.json``, validation, ``.tar`` packing
"""

__version__ = "0.1.0"
