"""The mapping progress bar, fed the way pycolmap's mapper callbacks feed it."""

from __future__ import annotations

from drkf_sfm.sfm import map_progress


def test_progress_counts_registered_images_per_model(capsys):
    with map_progress.Progress(10) as p:
        p.initial_pair()              # first model: the initial pair is 2 images
        for _ in range(3):
            p.next_image()
        assert p.bar.n == 5 and p.bar.total == 10
        p.initial_pair()              # a second model starts from its own pair
        assert p.bar.n == 2 and p.model == 2
        p.next_image()
    err = capsys.readouterr().err
    assert "[map] images registered" in err and "3/10" in err and "model 2" in err
