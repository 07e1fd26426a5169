"""The classical tracker's settings (`[tracker.classical]`), apart from its OpenCV code."""

from __future__ import annotations

from typing import Annotated

import msgspec


class ClassicalTrackerConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Settings of the classical tracker. Pixel sizes are pixels of the frames given.

    LK: window, pyramid levels, forward-backward tolerance. Patches: radius of the correlation
    patch (the stored query patch has twice that). Correlation thresholds: keep tracking
    (`track_min_ncc`), re-find a lost point near its guess (`reacquire_min_ncc`), accept a
    context-vote acquisition (`acquire_min_ncc`), accept a never-found point at its query-frame
    position (`prior_min_ncc`), renew the reference below `reference_renew_below_ncc`.
    Context: SIFT keypoints within `context_radius_px` (at most `context_keypoints`), matched
    with Lowe's `ratio_test`; >= `min_votes` votes within `vote_tolerance_px` make a location.
    Search cost: `detect_max_side_px` (downscaling for SIFT), `roi_side_px` (window of the
    periodic search for lost points), `window_search_interval`, `full_search_interval`.
    Changing any field changes `fingerprint()`, so stored query features must be recomputed.
    """

    lk_window_px: Annotated[int, msgspec.Meta(ge=5, le=63)] = 21
    lk_levels: Annotated[int, msgspec.Meta(ge=0, le=6)] = 3
    forward_backward_max_px: Annotated[float, msgspec.Meta(gt=0.0, le=10.0)] = 1.0
    patch_radius_px: Annotated[int, msgspec.Meta(ge=3, le=24)] = 8
    track_min_ncc: Annotated[float, msgspec.Meta(ge=-1.0, le=1.0)] = 0.6
    reacquire_min_ncc: Annotated[float, msgspec.Meta(ge=-1.0, le=1.0)] = 0.8
    acquire_min_ncc: Annotated[float, msgspec.Meta(ge=-1.0, le=1.0)] = 0.7
    prior_min_ncc: Annotated[float, msgspec.Meta(ge=-1.0, le=1.0)] = 0.95
    local_search_radius_px: Annotated[int, msgspec.Meta(ge=1, le=128)] = 16
    neighbour_radius_px: Annotated[float, msgspec.Meta(gt=0.0)] = 64.0
    context_radius_px: Annotated[float, msgspec.Meta(gt=0.0, le=256.0)] = 40.0
    context_keypoints: Annotated[int, msgspec.Meta(ge=1, le=128)] = 24
    sift_max_features: Annotated[int, msgspec.Meta(ge=0)] = 2000
    detect_max_side_px: Annotated[int, msgspec.Meta(ge=64)] = 400
    roi_side_px: Annotated[int, msgspec.Meta(ge=32)] = 192
    ratio_test: Annotated[float, msgspec.Meta(gt=0.0, le=1.0)] = 0.8
    vote_tolerance_px: Annotated[float, msgspec.Meta(gt=0.0)] = 4.0
    min_votes: Annotated[int, msgspec.Meta(ge=1)] = 2
    acquire_search_radius_px: Annotated[int, msgspec.Meta(ge=1, le=64)] = 6
    drift_correction: bool = True
    reference_renew_below_ncc: Annotated[float, msgspec.Meta(ge=-1.0, le=1.0)] = 0.8
    drift_correction_max_px: Annotated[float, msgspec.Meta(gt=0.0)] = 2.0
    window_search_interval: Annotated[int, msgspec.Meta(ge=1)] = 2
    full_search_interval: Annotated[int, msgspec.Meta(ge=1)] = 5
