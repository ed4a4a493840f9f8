//! The `sam-onnx` segmenter: Segment Anything as an image encoder plus a prompt decoder, both
//! ONNX, one box prompt per detection.
//!
//! Encoder: one float input `1x3x1024x1024` (any name; the image resized so its longest side is
//! 1024, normalised with mean (123.675, 116.28, 103.53) and std (58.395, 57.12, 57.375), zero
//! padded bottom/right) and an output `1x256x64x64` (the one named `image_embeddings` when
//! there are several). That is SAM's `image_encoder` exported on its own, as SAM, SAM-HQ and
//! MobileSAM encoder exports are.
//!
//! Decoder: the official export (`segment-anything/scripts/export_onnx_model.py`, also used by
//! MobileSAM): inputs `image_embeddings` `1x256x64x64`, `point_coords` `1xNx2` (1024 frame),
//! `point_labels` `1xN`, `mask_input` `1x1x256x256`, `has_mask_input` `1`, `orig_im_size` `2`
//! (f32, or i64 as some re-exports have it); outputs `masks` `1xMxHxW` (logits at the original
//! size), `iou_predictions` `1xM` (and `low_res_masks`, unused). A box is the two points
//! `(x0, y0)`, `(x1, y1)` with labels 2 and 3, no mask input. With `M > 1` (an export without
//! `--return-single-mask`) the mask is chosen as the official `SamOnnxModel.select_masks` does.
//! EfficientSAM's export (`batched_images`, `batched_point_coords`, 5-D `output_masks`) has another
//! interface and is rejected with a message saying so.
//!
//! Encoding is done once per image, or once per tile when `tile_size` is set (a box is prompted in
//! the tile that holds it with the widest margin, or the whole image when none holds it), and
//! cached for all boxes of that image. Mask pixels are those with logit `> mask_threshold`
//! inside the box grown by `box_margin` of its size on each side.

use std::collections::BTreeMap;
use std::path::PathBuf;

use image::RgbImage;
use ort::value::{Tensor, TensorElementType, TensorRef};
use serde::{Deserialize, Serialize};

use super::boxes::BBox;
use super::letterbox::{sam_encoder_input, sam_resize_size, tiles, Tile};
use super::runtime::{run_error, shape_fits, tensor_sig, Model, RuntimeConfig};
use super::{Detection, LocalMask, PerceiveError, Segmenter};

/// SAM's input side.
pub const SAM_SIZE: u32 = 1024;
const EMBED_SHAPE: [usize; 4] = [1, 256, 64, 64];

/// Settings of the SAM ONNX segmenter (config table `[perceive.sam]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SamConfig {
    pub encoder: Option<PathBuf>,
    pub decoder: Option<PathBuf>,
    /// Encoder tile side in source pixels; 0 = the whole image (one encoder pass per image).
    pub tile_size: u32,
    /// Overlap of encoder tiles as a fraction of their side.
    pub tile_overlap: f32,
    /// Mask pixels are kept within the box grown by this fraction of its width/height per side.
    pub box_margin: f32,
    /// Logit threshold (SAM: 0).
    pub mask_threshold: f32,
}

impl Default for SamConfig {
    fn default() -> Self {
        Self {
            encoder: None,
            decoder: None,
            tile_size: 0,
            tile_overlap: 0.25,
            box_margin: 0.1,
            mask_threshold: 0.0,
        }
    }
}

/// Index of the mask to use among `M` candidates, as the official ONNX export's
/// `select_masks`: score `iou[i] + (n_points - 2.5) * (1000 if i == 0 else 0)`, best score wins
/// (for a box, two points, that is the best of the multimask outputs 1..M).
pub fn select_mask(iou: &[f32], n_points: usize) -> usize {
    let mut best = (0, f32::NEG_INFINITY);
    for (i, &s) in iou.iter().enumerate() {
        let w = if i == 0 && iou.len() > 1 { (n_points as f32 - 2.5) * 1000.0 } else { 0.0 };
        if s + w > best.1 {
            best = (i, s + w);
        }
    }
    best.0
}

/// The SAM ONNX segmenter.
pub struct SamSegmenter {
    encoder: Model,
    decoder: Model,
    enc_input: String,
    enc_output: usize,
    size_is_i64: bool,
    cfg: SamConfig,
    mask_input: Vec<f32>,
    /// Encoder runs so far.
    pub encoder_runs: usize,
    /// Decoder runs so far.
    pub decoder_runs: usize,
}

impl std::fmt::Debug for SamSegmenter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SamSegmenter")
            .field("encoder", &self.encoder)
            .field("decoder", &self.decoder)
            .finish()
    }
}

const DECODER_INPUTS: [(&str, &[Option<i64>]); 6] = [
    ("image_embeddings", &[Some(1), Some(256), Some(64), Some(64)]),
    ("point_coords", &[Some(1), None, Some(2)]),
    ("point_labels", &[Some(1), None]),
    ("mask_input", &[Some(1), Some(1), Some(256), Some(256)]),
    ("has_mask_input", &[Some(1)]),
    ("orig_im_size", &[Some(2)]),
];

impl SamSegmenter {
    /// Opens the encoder and decoder named by `cfg` and checks their layouts.
    pub fn open(cfg: &SamConfig, rt: &RuntimeConfig) -> Result<Self, PerceiveError> {
        if !(0.0..0.9).contains(&cfg.tile_overlap) || !(cfg.box_margin >= 0.0) {
            return Err(PerceiveError::Config(format!(
                "sam.tile_overlap must be in [0, 0.9) and sam.box_margin >= 0, found {} and {}",
                cfg.tile_overlap, cfg.box_margin
            )));
        }
        let need = |p: &Option<PathBuf>, what: &str| {
            p.clone().ok_or_else(|| {
                PerceiveError::Config(format!("segmenter sam-onnx needs the {what} (--{what} or sam.{what})"))
            })
        };
        let (enc_path, dec_path) = (need(&cfg.encoder, "encoder")?, need(&cfg.decoder, "decoder")?);
        let encoder = Model::open("SAM encoder", &enc_path, rt)?;
        let decoder = Model::open("SAM decoder", &dec_path, rt)?;

        const EXPECT_ENC_IN: &str = "one input f32[1,3,1024,1024] (normalised, padded image)";
        let ins = encoder.session.inputs();
        let enc_in = ins.first().and_then(tensor_sig).filter(|(_, ty, s)| {
            ins.len() == 1
                && *ty == TensorElementType::Float32
                && shape_fits(s, &[Some(1), Some(3), Some(1024), Some(1024)])
        });
        let Some((enc_input, _, _)) = enc_in else {
            return Err(encoder.mismatch("inputs", EXPECT_ENC_IN));
        };
        let enc_input = enc_input.to_string();
        let emb_shape: Vec<Option<i64>> = EMBED_SHAPE.iter().map(|&d| Some(d as i64)).collect();
        let outs = encoder.session.outputs();
        let fits: Vec<(usize, &str)> = outs
            .iter()
            .enumerate()
            .filter_map(|(i, o)| tensor_sig(o).map(|s| (i, s)))
            .filter(|(_, (_, ty, s))| *ty == TensorElementType::Float32 && shape_fits(s, &emb_shape))
            .map(|(i, (n, _, _))| (i, n))
            .collect();
        let enc_output = match fits.iter().find(|(_, n)| *n == "image_embeddings").or(fits.first()) {
            Some((i, _)) => *i,
            None => return Err(encoder.mismatch("outputs", "an output f32[1,256,64,64] (image_embeddings)")),
        };

        let names: Vec<&str> = decoder.session.inputs().iter().map(|o| o.name()).collect();
        let expect_dec =
            "image_embeddings f32[1,256,64,64], point_coords f32[1,N,2], point_labels f32[1,N], \
                          mask_input f32[1,1,256,256], has_mask_input f32[1], orig_im_size f32[2] \
                          (official SAM / MobileSAM export)";
        if names.contains(&"batched_point_coords") || names.contains(&"batched_images") {
            return Err(decoder.mismatch(
                "inputs",
                format!(
                    "{expect_dec}; this looks like an EfficientSAM export, whose interface is not supported"
                ),
            ));
        }
        let mut size_is_i64 = false;
        for (name, shape) in DECODER_INPUTS {
            let sig = decoder.session.inputs().iter().find(|o| o.name() == name).and_then(tensor_sig);
            let ok = match sig {
                Some((_, TensorElementType::Float32, s)) => shape_fits(&s, shape),
                Some((_, TensorElementType::Int64, s)) if name == "orig_im_size" => {
                    size_is_i64 = true;
                    shape_fits(&s, shape)
                }
                _ => false,
            };
            if !ok {
                return Err(decoder.mismatch("inputs", expect_dec));
            }
        }
        if names.len() != DECODER_INPUTS.len() {
            return Err(decoder.mismatch("inputs", expect_dec));
        }
        let out_names: Vec<&str> = decoder.session.outputs().iter().map(|o| o.name()).collect();
        if !out_names.contains(&"masks") || !out_names.contains(&"iou_predictions") {
            return Err(
                decoder.mismatch("outputs", "masks f32[1,M,H,W], iou_predictions f32[1,M], low_res_masks")
            );
        }
        Ok(Self {
            encoder,
            decoder,
            enc_input,
            enc_output,
            size_is_i64,
            cfg: cfg.clone(),
            mask_input: vec![0.0; 256 * 256],
            encoder_runs: 0,
            decoder_runs: 0,
        })
    }

    /// The image embedding of `img` (`1x256x64x64`).
    pub fn encode(&mut self, img: &RgbImage) -> Result<Vec<f32>, PerceiveError> {
        let t = sam_encoder_input(img, SAM_SIZE);
        let s = SAM_SIZE as usize;
        let input =
            TensorRef::from_array_view(([1usize, 3, s, s], &t[..])).map_err(|e| self.encoder.run_error(e))?;
        self.encoder_runs += 1;
        let Model { session, role, path } = &mut self.encoder;
        let (role, path) = (*role, path.as_path());
        let outputs = session
            .run(ort::inputs![self.enc_input.as_str() => input])
            .map_err(|e| run_error(role, path, e))?;
        let (shape, data) =
            outputs[self.enc_output].try_extract_tensor::<f32>().map_err(|e| run_error(role, path, e))?;
        if shape.iter().map(|&d| d as usize).ne(EMBED_SHAPE.iter().copied()) {
            return Err(run_error(
                role,
                path,
                format!("embedding has shape {:?}, expected [1,256,64,64]", &shape[..]),
            ));
        }
        Ok(data.to_vec())
    }

    /// Mask logits (`h x w`, row-major) of box `b` (pixels of the encoded `w x h` image).
    pub fn decode(&mut self, emb: &[f32], b: &BBox, w: u32, h: u32) -> Result<Vec<f32>, PerceiveError> {
        let (nw, nh) = sam_resize_size(w, h, SAM_SIZE);
        let (sx, sy) = (nw as f32 / w as f32, nh as f32 / h as f32);
        let coords = vec![b.x0 * sx, b.y0 * sy, b.x1 * sx, b.y1 * sy];
        let err = |e: ort::Error| self.decoder.run_error(e);
        let emb_t = TensorRef::from_array_view((EMBED_SHAPE, emb)).map_err(err)?;
        let coords_t = Tensor::from_array(([1usize, 2, 2], coords)).map_err(err)?;
        let labels_t = Tensor::from_array(([1usize, 2], vec![2f32, 3.0])).map_err(err)?;
        let mask_t =
            TensorRef::from_array_view(([1usize, 1, 256, 256], &self.mask_input[..])).map_err(err)?;
        let has_t = Tensor::from_array(([1usize], vec![0f32])).map_err(err)?;
        let size_v: ort::session::SessionInputValue = if self.size_is_i64 {
            Tensor::from_array(([2usize], vec![i64::from(h), i64::from(w)])).map_err(err)?.into()
        } else {
            Tensor::from_array(([2usize], vec![h as f32, w as f32])).map_err(err)?.into()
        };
        self.decoder_runs += 1;
        let Model { session, role, path } = &mut self.decoder;
        let (role, path) = (*role, path.as_path());
        let outputs = session
            .run(ort::inputs![
                "image_embeddings" => emb_t,
                "point_coords" => coords_t,
                "point_labels" => labels_t,
                "mask_input" => mask_t,
                "has_mask_input" => has_t,
                "orig_im_size" => size_v,
            ])
            .map_err(|e| run_error(role, path, e))?;
        let (ishape, iou) =
            outputs["iou_predictions"].try_extract_tensor::<f32>().map_err(|e| run_error(role, path, e))?;
        let (mshape, masks) =
            outputs["masks"].try_extract_tensor::<f32>().map_err(|e| run_error(role, path, e))?;
        let plane = w as usize * h as usize;
        let m = masks.len() / plane.max(1);
        if mshape.len() != 4
            || mshape[2] != i64::from(h)
            || mshape[3] != i64::from(w)
            || m == 0
            || ishape.len() != 2
        {
            return Err(run_error(
                role,
                path,
                format!(
                    "masks have shape {:?} and iou_predictions {:?}, expected [1,M,{h},{w}] and [1,M]",
                    &mshape[..],
                    &ishape[..]
                ),
            ));
        }
        let k = select_mask(&iou[..m.min(iou.len())], 2);
        Ok(masks[k * plane..(k + 1) * plane].to_vec())
    }
}

impl Segmenter for SamSegmenter {
    fn name(&self) -> &'static str {
        "sam-onnx"
    }

    fn segment(&mut self, img: &RgbImage, dets: &[Detection]) -> Result<Vec<LocalMask>, PerceiveError> {
        let (w, h) = img.dimensions();
        let whole = Tile { x: 0, y: 0, w, h };
        let tile_list = if self.cfg.tile_size == 0 || (w <= self.cfg.tile_size && h <= self.cfg.tile_size) {
            vec![]
        } else {
            tiles(w, h, self.cfg.tile_size, self.cfg.tile_overlap)
        };
        let mut cache: BTreeMap<usize, Vec<f32>> = BTreeMap::new();
        let mut out = Vec::with_capacity(dets.len());
        for d in dets {
            let region = tile_list
                .iter()
                .enumerate()
                .filter(|(_, t)| t.contains(&d.bbox))
                .max_by(|a, b| a.1.margin(&d.bbox).total_cmp(&b.1.margin(&d.bbox)).then(b.0.cmp(&a.0)))
                .map_or(tile_list.len(), |(i, _)| i);
            let tile = tile_list.get(region).copied().unwrap_or(whole);
            if let std::collections::btree_map::Entry::Vacant(e) = cache.entry(region) {
                e.insert(if tile == whole { self.encode(img)? } else { self.encode(&tile.crop(img))? });
            }
            let b = d.bbox.translate(-(tile.x as f32), -(tile.y as f32));
            let logits = self.decode(&cache[&region], &b, tile.w, tile.h)?;
            // Keep pixels inside the box grown by the margin, within the tile.
            let (mx, my) = (b.width() * self.cfg.box_margin, b.height() * self.cfg.box_margin);
            let grown = BBox::new(b.x0 - mx, b.y0 - my, b.x1 + mx, b.y1 + my);
            let (x0, y0, x1, y1) = grown.pixel_range(tile.w, tile.h);
            let (mw, mh) = (x1 - x0, y1 - y0);
            let mut bits = vec![false; mw as usize * mh as usize];
            for y in 0..mh {
                for x in 0..mw {
                    let v = logits[(y0 + y) as usize * tile.w as usize + (x0 + x) as usize];
                    bits[(y * mw + x) as usize] = v > self.cfg.mask_threshold;
                }
            }
            out.push(LocalMask { x: tile.x + x0, y: tile.y + y0, w: mw, h: mh, bits });
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn select_mask_as_official_export() {
        // One mask: it.
        assert_eq!(select_mask(&[0.1], 2), 0);
        // Four masks, box prompt (2 points): best of 1..4 even when mask 0 scores higher.
        assert_eq!(select_mask(&[0.99, 0.5, 0.8, 0.7], 2), 2);
        // Three or more points: mask 0 gets +500 and wins.
        assert_eq!(select_mask(&[0.1, 0.5, 0.8, 0.7], 3), 0);
    }
}
