//! Per-view instance masks: `masks/<view>.json` and `gt/masks/<view>.json`, COCO RLE.
//!
//! RLE follows COCO: counts of alternating runs of 0 and 1 in column-major (Fortran) order,
//! starting with a run of zeros (possibly of length 0); `size` is `[height, width]`.

use serde::{Deserialize, Serialize};

/// COCO run-length encoding of one binary mask.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Rle {
    /// `[height, width]`.
    pub size: [u32; 2],
    pub counts: Vec<u32>,
}

/// One instance in a view.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Instance {
    /// Head id for ground truth; running index for detections.
    pub id: u32,
    /// `[x, y, width, height]` in pixels (COCO convention).
    pub bbox: [f64; 4],
    pub score: f64,
    /// Number of mask pixels.
    pub area: u64,
    pub segmentation: Rle,
    /// Ground truth only: fraction of the head's unoccluded silhouette in this view that is
    /// visible (1.0 = fully visible).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub visibility: Option<f64>,
}

/// Contents of one `masks/<view>.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ViewMasks {
    pub view: String,
    pub width: u32,
    pub height: u32,
    pub instances: Vec<Instance>,
}
