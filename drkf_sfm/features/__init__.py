"""Local features: ``extract`` is the stage that writes features.h5 (hloc's layout, read and
written only by ``h5io``); ``extractors/`` holds the extractor plug-ins (one module each, the
registry, and the ``drkf_sfm.extractors`` entry points); ``confs`` the named confs; ``images``
the one place that decodes photos."""
