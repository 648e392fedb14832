"""Structure from motion on pycolmap: ``reconstruct`` runs every stage (``stages`` records what
each was made from, so a re-run resumes); ``survey`` reads the photos' EXIF once (``exif``: GPS
and focal priors); ``database`` builds and verifies the COLMAP database; ``mapping`` runs the
mapper; ``georef`` registers the model to GPS in a local ENU frame; ``report`` writes report.json
and the overview."""
