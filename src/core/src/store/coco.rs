//! COCO instance-segmentation files (`masks.coco.json`): the per-view masks of a dataset or a
//! result as one file that `pycocotools.coco.COCO`, CVAT and Label Studio import, and the way
//! back (a COCO file from an annotation tool becomes `masks/<view>.json`).
//!
//! Written: `images` (`id` from 1, `file_name` as given — the dataset's image file name —,
//! `width`, `height`), `annotations` (`id` from 1, `image_id`, `category_id` 1, `segmentation`
//! as compressed RLE `{size: [h, w], counts: "<string>"}`, `area`, `bbox` `[x, y, w, h]`,
//! `iscrowd` 0, `score`), one category `wheat_head` (id 1). Read: the same, with `counts` as a
//! string or a list, extra keys (`info`, `licenses`, tool attributes) ignored; polygon
//! segmentations are refused with a line saying so. A view is the `file_name`'s stem.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::atomic::{read_json, write_json};
use super::error::{Result, StoreError};
use super::masks::{Instance, Rle, ViewMasks};

/// The one category of our files.
pub const CATEGORY: &str = "wheat_head";

/// A COCO file (the parts we read and write).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CocoFile {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub info: Option<serde_json::Value>,
    pub images: Vec<CocoImage>,
    pub annotations: Vec<CocoAnnotation>,
    pub categories: Vec<CocoCategory>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CocoImage {
    pub id: u64,
    pub file_name: String,
    pub width: u32,
    pub height: u32,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CocoCategory {
    pub id: u64,
    pub name: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub supercategory: Option<String>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CocoAnnotation {
    pub id: u64,
    pub image_id: u64,
    pub category_id: u64,
    pub segmentation: Segmentation,
    pub area: f64,
    pub bbox: [f64; 4],
    #[serde(default)]
    pub iscrowd: u8,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub score: Option<f64>,
}

/// An annotation's mask: RLE (written compressed), or polygons (read only to be refused).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Segmentation {
    Rle(CocoRle),
    Polygons(Vec<Vec<f64>>),
}

/// RLE as COCO files hold it: `counts` compressed (pycocotools' string) or a list.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CocoRle {
    pub size: [u32; 2],
    pub counts: Counts,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Counts {
    Compressed(String),
    List(Vec<u32>),
}

impl CocoFile {
    /// One file for `views`; `file_name(view)` is each image's `file_name` (the dataset's
    /// image file name, e.g. `p1_c03.png`).
    pub fn from_views(views: &[ViewMasks], file_name: impl Fn(&str) -> String) -> CocoFile {
        let mut images = Vec::with_capacity(views.len());
        let mut annotations = Vec::new();
        for (i, v) in views.iter().enumerate() {
            let image_id = i as u64 + 1;
            images.push(CocoImage {
                id: image_id,
                file_name: file_name(&v.view),
                width: v.width,
                height: v.height,
            });
            for inst in &v.instances {
                let seg = &inst.segmentation;
                annotations.push(CocoAnnotation {
                    id: annotations.len() as u64 + 1,
                    image_id,
                    category_id: 1,
                    segmentation: Segmentation::Rle(CocoRle {
                        size: seg.size,
                        counts: Counts::Compressed(seg.to_coco_string()),
                    }),
                    area: inst.area as f64,
                    bbox: inst.bbox,
                    iscrowd: 0,
                    score: Some(inst.score),
                });
            }
        }
        let categories =
            vec![CocoCategory { id: 1, name: CATEGORY.into(), supercategory: Some("plant".into()) }];
        CocoFile { info: None, images, annotations, categories }
    }

    /// The masks of every image, one [`ViewMasks`] per image (view = the `file_name`'s stem),
    /// instances numbered from 1 in annotation order, score 1 where the file has none.
    /// `path` names the file in errors.
    pub fn to_views(&self, path: &Path) -> Result<Vec<ViewMasks>> {
        let bad = |msg: String| StoreError::invalid(path, msg);
        let mut by_id: BTreeMap<u64, usize> = BTreeMap::new();
        let mut views = Vec::with_capacity(self.images.len());
        for img in &self.images {
            let stem = Path::new(&img.file_name)
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .filter(|s| !s.is_empty())
                .ok_or_else(|| bad(format!("image {}: file_name {:?} has no stem", img.id, img.file_name)))?;
            if by_id.insert(img.id, views.len()).is_some() {
                return Err(bad(format!("image id {} appears twice", img.id)));
            }
            views.push(ViewMasks { view: stem, width: img.width, height: img.height, instances: Vec::new() });
        }
        for a in &self.annotations {
            let at = format!("annotation {}", a.id);
            let &vi = by_id
                .get(&a.image_id)
                .ok_or_else(|| bad(format!("{at}: no image with id {}", a.image_id)))?;
            let v = &mut views[vi];
            let rle = match &a.segmentation {
                Segmentation::Polygons(_) => {
                    return Err(bad(format!(
                        "{at}: polygon segmentation is not supported; export the masks as RLE"
                    )))
                }
                Segmentation::Rle(r) => {
                    if r.size != [v.height, v.width] {
                        return Err(bad(format!(
                            "{at}: size [h, w] = {:?}, image {} is {}x{}",
                            r.size, a.image_id, v.width, v.height
                        )));
                    }
                    match &r.counts {
                        Counts::Compressed(s) => Rle::from_coco_string(v.height, v.width, s),
                        Counts::List(c) => {
                            let rle = Rle { size: r.size, counts: c.clone() };
                            rle.validate().map(|()| rle)
                        }
                    }
                    .map_err(|e| bad(format!("{at}: {e}")))?
                }
            };
            let id = v.instances.len() as u32 + 1;
            v.instances.push(Instance::from_rle(id, rle, a.score.unwrap_or(1.0)));
        }
        for v in &views {
            v.validate().map_err(|e| bad(format!("image {}: {e}", v.view)))?;
        }
        Ok(views)
    }

    /// Reads a COCO file.
    pub fn read(path: impl AsRef<Path>) -> Result<CocoFile> {
        read_json(path.as_ref())
    }

    /// Writes it atomically.
    pub fn write(&self, path: impl AsRef<Path>) -> Result<()> {
        write_json(path.as_ref(), self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn view(name: &str) -> ViewMasks {
        let (w, h) = (7, 5);
        let mut labels = vec![0u32; (w * h) as usize];
        for y in 1..4 {
            labels[(y * w + 2) as usize] = 1;
            labels[(y * w + 3) as usize] = 1;
        }
        labels[(4 * w + 6) as usize] = 2;
        ViewMasks::from_labels(name, w, h, &labels)
    }

    #[test]
    fn views_round_trip_through_a_coco_file() {
        let views = vec![view("p1_c01"), view("p1_c02")];
        let coco = CocoFile::from_views(&views, |v| format!("{v}.png"));
        assert_eq!(coco.images.len(), 2);
        assert_eq!(coco.annotations.len(), 4);
        assert_eq!(coco.annotations[3].id, 4);
        assert_eq!(coco.annotations[3].image_id, 2);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("masks.coco.json");
        coco.write(&path).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.contains("\"counts\":\"") || text.contains("\"counts\": \""), "compressed: {text}");
        let back = CocoFile::read(&path).unwrap().to_views(&path).unwrap();
        assert_eq!(back, views);
    }

    #[test]
    fn bad_files_are_one_line_errors_naming_the_annotation() {
        let p = Path::new("x.coco.json");
        let mut coco = CocoFile::from_views(&[view("a")], |v| format!("{v}.png"));
        coco.annotations[1].image_id = 9;
        let e = coco.to_views(p).unwrap_err().to_string();
        assert!(e.contains("annotation 2: no image with id 9"), "{e}");
        let mut coco = CocoFile::from_views(&[view("a")], |v| format!("{v}.png"));
        coco.annotations[0].segmentation = Segmentation::Polygons(vec![vec![0.0, 0.0, 1.0, 0.0, 1.0, 1.0]]);
        let e = coco.to_views(p).unwrap_err().to_string();
        assert!(e.contains("annotation 1: polygon segmentation is not supported"), "{e}");
        let mut coco = CocoFile::from_views(&[view("a")], |v| format!("{v}.png"));
        coco.images[0].width = 8;
        let e = coco.to_views(p).unwrap_err().to_string();
        assert!(e.contains("annotation 1: size [h, w] = [5, 7], image 1 is 8x5"), "{e}");
        assert!(!e.contains('\n'));
    }
}
