"""gma: Granular Micromechanics Approach for transversely isotropic packings,
and the tools that connect it to discrete simulations (YADE and the in-house
engine ``gma.pma``).

``gma`` never imports YADE. The modules that YADE's own Python imports (``gma.scene``,
``gma.record``, ``gma.hertz``, ``gma.conventions``, ``gma.geometry``, ``gma.packing``,
``gma.progress``, ``gma.compaction``, ``gma.parallel``, ``gma.yade_process``) use the
standard library and numpy alone.
"""

__version__ = "0.1.0"
