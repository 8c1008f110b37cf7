"""The ``v2r`` command line: the commands (``app``), their shared contract (``support``) and the
console script's signal handling (``console``)."""
