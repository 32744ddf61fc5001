"""The training source a config names: one source or a weighted mixture (``--data a,b
--data-weights wa,wb``), built and checked before anything of a run is written."""

from __future__ import annotations

from typing import Any

from sand_jax.data.disk_cache import CachedSource, cache_key
from sand_jax.data.mixture import Mixture
from sand_jax.data.photos import expand_photo_groups, load_photo, resolve_photos
from sand_jax.data.record import DataError, PairSource
from sand_jax.data.sources import build_source
from train.config import ConfigError, TrainConfig

__all__ = ["HOMOGRAPHY_DEFAULTS", "build_training_source", "homography_options", "training_photos",
           "validation_sources"]


def training_photos(config: TrainConfig) -> tuple[str, ...]:
    """The photo names ``config.photos`` stands for (groups ``train`` and ``grey`` expanded)."""
    return expand_photo_groups(config.photos or ("train",))


def _photo_sizes(photos) -> list[tuple[int, int]]:
    try:
        return [(p if not isinstance(p, str) else load_photo(p)).shape[:2] for p in resolve_photos(photos)[1]]
    except DataError as e:
        raise ConfigError(f"photos: {e}") from None


def _check_crop_fits_photos(crop_hw, photos) -> None:
    sizes = _photo_sizes(photos)
    if not any(h >= crop_hw[0] and w >= crop_hw[1] for h, w in sizes):
        raise ConfigError(
            f"crop-hw: {tuple(crop_hw)} is larger than every training photo "
            f"(largest {max(sizes)})"
        )


HOMOGRAPHY_DEFAULTS = {"max_rotation_deg": 20.0, "scale_range": (0.75, 1.33), "perspective": 0.2,
                       "viewpoint_deg": 0.0, "illumination": 0.0}


def homography_options(config: TrainConfig) -> dict[str, Any]:
    """The homography ranges of ``config`` that differ from the defaults (so that a run with
    the defaults keeps its data-cache key)."""
    return {k: getattr(config, k) for k, v in HOMOGRAPHY_DEFAULTS.items() if getattr(config, k) != v}


def _source_options(config: TrainConfig, name: str) -> dict[str, Any]:
    options: dict[str, Any] = {
        "crop_hw": tuple(config.crop_hw),
        "n_positives": config.positives,
        "min_positives": config.min_positives,
    }
    if name in ("photos", "scenes", "stereo"):
        options["strength"] = config.augment
        options["photos"] = training_photos(config)
        if name == "stereo":
            options["cameras"] = ("stereo",)
        if name == "photos":
            _check_crop_fits_photos(config.crop_hw, options["photos"])
            options.update(homography_options(config))
        else:
            _photo_sizes(options["photos"])  # every name must be a photo (scenes texture with them)
            if config.scene_photo_fraction != 0.25:  # the default stays out of the cache key
                options["photo_fraction"] = config.scene_photo_fraction
    elif name == "kitti":
        options.update(root=config.kitti_root, sequences=tuple(config.sequences))
    else:
        options["root"] = config.data_root
        if name == "depth" and config.depth_scale:
            options["depth_scale"] = config.depth_scale
    return options


def build_training_source(config: TrainConfig, *, cache: str | None = None) -> PairSource:
    """The ``PairSource`` that ``config.data`` names (a :class:`Mixture` for several names);
    bad paths, options or sizes are a :class:`ConfigError` naming the source. With ``cache``
    (``--data-cache DIR``) each source's records are kept on disk and reused by later runs
    (:class:`sand_jax.data.disk_cache.CachedSource`: the same records, bit for bit)."""
    sources = []
    for name in config.data_sources:
        options = _source_options(config, name)  # its own ConfigErrors name the flag
        try:
            source = build_source("scenes" if name == "stereo" else name, **options)
        except ValueError as e:  # DataError included: the sources name the file or setting
            raise ConfigError(f"data ({name}): {e}") from None
        if cache:
            source = CachedSource(source, cache, cache_key(name, options))
        sources.append(source)
    if len(sources) == 1:
        return sources[0]
    return Mixture(sources, config.data_weights)


def validation_sources(config: TrainConfig) -> dict[str, PairSource]:
    """The sources of ``config.validation``'s domains, each with the run's crop, positives and
    data settings: ``scenes`` (rendered scenes, every camera kind), ``stereo`` (rendered
    rectified stereo pairs) and ``photos`` (homography pairs of ``config.validation_photos``,
    a folder never trained on, with the run's homography ranges). Their records are drawn
    with the evaluation seed, which training never draws; bad folders are a
    :class:`ConfigError` naming the flag."""
    common = {"crop_hw": tuple(config.crop_hw), "n_positives": config.positives,
              "min_positives": config.min_positives, "strength": config.augment}
    sources: dict[str, PairSource] = {}
    for name in config.validation:
        try:
            if name == "photos":
                _, photos = resolve_photos([config.validation_photos])
                train_names = set(resolve_photos(training_photos(config))[0])
                shared = sorted(train_names & set(resolve_photos([config.validation_photos])[0]))
                if shared:
                    raise ConfigError(f"validation-photos: {shared[:3]} are also training photos")
                sources[name] = build_source("photos", photos=photos, **common, **homography_options(config))
            else:
                options = {**common, "photos": training_photos(config)}
                if config.scene_photo_fraction != 0.25:
                    options["photo_fraction"] = config.scene_photo_fraction
                if name == "stereo":
                    options["cameras"] = ("stereo",)
                sources[name] = build_source("scenes", **options)
        except ConfigError:
            raise
        except ValueError as e:
            raise ConfigError(f"validation ({name}): {e}") from None
    return sources
