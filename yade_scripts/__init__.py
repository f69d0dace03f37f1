"""Scripts run inside YADE (``yade -n -x yade_scripts/<script>.py ...``) and their shared modules:
``yadelib`` (the YADE model: build, relax, measure, probe) and ``yade_engine`` (YadeEngine, the
engine gma.compaction's driver runs inside the yade process).

``yadelib`` imports YADE only inside the functions that need it, so its pure
numpy parts (wall layout, record quantities, checks) import and are tested in
the project's virtual environment as well.
"""
