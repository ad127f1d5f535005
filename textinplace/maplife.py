"""A map's life after it is built: re-mapping a floor or an area of it from a new mapping run.

The map side (removing, the change log, compaction, merging) is :class:`~textinplace.mapstore.MapStore`'s;
this module adds what needs the networks.
"""

from __future__ import annotations

from pathlib import Path

from textinplace.api import Extractor, image_entries, index_images
from textinplace.mapstore import Area, MapError, MapStore, inside, some_keys


def replace_run(
    map_dir: str | Path,
    run_dir: str | Path,
    floor: int,
    area: Area | None = None,
    skip_bad: bool = False,
    progress: bool = True,
    building: str | None = None,
) -> tuple[list[str], list[str]]:
    """Replace the place a new mapping run covers: the map's images on ``floor`` (of ``building``, in a
    map of several; inside ``area``, (x0, y0, x1, y1) metres, when given) go and the run's images
    (``run_dir``, named as for indexing, of ``building``) come in, one transaction after the whole run
    is extracted: a reader, or a map opened after a crash, has the old place or the new one.

    Returns:
        (keys removed, keys added).

    Raises:
        MapError: a run image off that floor or area (named), or a run key that another image of the map
            keeps; nothing is changed. LayoutError, ImageLoadError: as for indexing.
    """
    entries = image_entries(run_dir, building)
    outside = [e.key for e in entries if e.pose.floor != floor or not inside(e.pose, area)]
    if outside:
        raise MapError(
            f"{run_dir}: {some_keys(outside)} not on floor {floor}{'' if area is None else f' inside {area}'}; "
            "a run replaces the place it covers: give the floor and area it was taken in"
        )
    store = MapStore.open(map_dir)
    try:
        where = f"floor={floor}" + ("" if building is None else f" and building={building}")
        covered = store.select(where, area=area)
        store.check_change(covered, [e.key for e in entries])
        extractor = Extractor(store.model)
        skipped = set(index_images(store, extractor, entries, skip_bad, progress, "re-mapping", replacing=covered))
        return covered, [e.key for e in entries if str(e.path) not in skipped]
    finally:
        store.close()
