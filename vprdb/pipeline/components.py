"""The models a map was built with, made from its settings (one place for the ingest and query flows)."""

from __future__ import annotations

import numpy as np

from ..config import MapSettings
from ..models import Extractor, GlobalEncoder, Matcher, get_encoder, get_extractor, get_matcher


def build_encoder(settings: MapSettings, vocabulary: np.ndarray | None) -> GlobalEncoder:
    encoder = get_encoder(
        settings.encoder, num_clusters=settings.num_clusters, weights=settings.encoder_weights
    )
    if vocabulary is not None and encoder.needs_vocabulary:
        encoder.set_vocabulary(vocabulary)
    return encoder


def build_extractor(settings: MapSettings) -> Extractor:
    return get_extractor(
        settings.extractor, max_keypoints=settings.max_keypoints, weights=settings.extractor_weights
    )


def build_matcher(name: str, settings: MapSettings, estimator: str | None = None) -> Matcher:
    """A matcher for the map's descriptors; `estimator` applies to mnn-ransac (others refuse it)."""
    return get_matcher(name, extractor=settings.extractor, estimator=estimator)
