"""Image pairs and matching: ``pairs`` chooses which photos to match (GPS neighbours,
exhaustive, sequential), ``match`` is the stage that writes matches.h5, ``matchers/`` holds the
matcher plug-ins (built-in and entry-point ``drkf_sfm.matchers``) and ``confs`` their named
settings."""
