//! The standard 3DGS PLY file (DESIGN.md §4), read and written bit-exactly.
//!
//! Layout written (binary little endian, one `vertex` element, every property `float`):
//! `x y z nx ny nz f_dc_0..2 f_rest_0..44 opacity scale_0..2 rot_0..3`, plus an optional
//! `instance` (`uint` or `float`, 0 = none) — what the reference trainer writes and standard
//! viewers open. Values are the raw parameters: `opacity` is the logit, `scale_*` the log scales,
//! `rot_*` the quaternion `(w, x, y, z)`. SH: `f_dc_c = sh[48i + c]`, and with `M` rest
//! coefficients per channel, `f_rest_{c*M + k - 1} = sh[48i + 3k + c]` for `k = 1..=M`
//! (channel-major in the file, coefficient-major in memory; see [`super::model`]). Normals are
//! written as zeros and ignored on reading.
//!
//! Reading accepts properties in any order, `nx ny nz` absent, lower SH degrees (0, 9 or 24
//! `f_rest`, the missing coefficients read as zero), unknown extra scalar properties (skipped),
//! and other elements only when they are empty (e.g. `element face 0`). Everything else is
//! refused with a one-line error saying what was expected and what was found: not a PLY, another
//! format, a missing property, a wrong type, a list property, a bad `f_rest` count, truncated
//! data, trailing data (vertex count mismatch).
//!
//! **Non-finite values are rejected**, on reading and on writing, with an error naming the vertex
//! and the property: a NaN or infinity in a model file means a diverged or corrupt training run,
//! and silently "fixing" it would hide that. Callers that want to keep going prune those
//! Gaussians first. Instance labels in `float` files must be integers in `0..=2^24`.
//!
//! Round trip: `write(read(f))` gives back the same bytes for any file this module writes, and
//! `read(write(g))` gives back `g` bit for bit (tested with signed zeros and subnormals).

use std::collections::HashMap;
use std::io::{self, BufRead, Read, Write};
use std::path::{Path, PathBuf};

use super::model::{Gaussians, SH_STRIDE};
use wheat3dgs_core::store::atomic::write_atomic;
use wheat3dgs_core::store::error::StoreError;
use wheat3dgs_core::store::ply_header::{self, HeaderError, Scalar};

/// Longest header accepted (bytes); a larger one is not a 3DGS PLY.
pub const MAX_HEADER_BYTES: usize = 64 * 1024;

/// Error reading or writing a 3DGS PLY.
#[derive(Debug, thiserror::Error)]
pub enum PlyError {
    #[error("I/O error: {err}")]
    Io { err: io::Error },
    #[error("not a PLY file: expected first line `ply`, found {found:?}")]
    NotPly { found: String },
    #[error("PLY header line {line}: {msg}")]
    Header { line: usize, msg: String },
    #[error("unsupported PLY format: expected `binary_little_endian 1.0`, found `{found}`")]
    Format { found: String },
    #[error("missing property `{name}`: expected `property float {name}` in element vertex")]
    MissingProperty { name: String },
    #[error("property `{name}`: expected type {expected}, found {found}")]
    WrongType { name: String, expected: &'static str, found: String },
    #[error("expected 0, 9, 24 or 45 `f_rest_*` properties (SH degree 0..3), found {found}")]
    ShCount { found: usize },
    #[error(
        "truncated vertex data: header declares {expected} vertices of {stride} bytes, file ends \
         in vertex {vertex} after {found} of {bytes} bytes"
    )]
    Truncated { expected: u64, stride: usize, vertex: u64, found: u64, bytes: u64 },
    #[error(
        "vertex count mismatch: header declares {expected} vertices of {stride} bytes, found {extra} \
         bytes after them"
    )]
    TrailingData { expected: u64, stride: usize, extra: u64 },
    #[error("vertex {vertex}: property `{property}` is not finite (found {value})")]
    NonFinite { vertex: usize, property: String, value: f32 },
    #[error("vertex {vertex}: instance label expected an integer in 0..=16777216, found {value}")]
    BadInstance { vertex: usize, value: f32 },
    #[error("instance labels: expected {expected} (one per Gaussian), found {found}")]
    InstanceCount { expected: usize, found: usize },
    #[error("model: {err}")]
    Model { err: super::model::ModelError },
    #[error("{err}")]
    Store { err: StoreError },
    #[error("{}: {err}", path.display())]
    File { path: PathBuf, err: Box<PlyError> },
}

impl From<io::Error> for PlyError {
    fn from(err: io::Error) -> Self {
        Self::Io { err }
    }
}

/// Scalar type of the optional `instance` property.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum InstanceType {
    #[default]
    U32,
    F32,
}

/// Per-Gaussian instance labels (0 = none) and the type they are stored as.
#[derive(Clone, Debug, PartialEq, Eq, Default)]
pub struct Instances {
    pub labels: Vec<u32>,
    pub ty: InstanceType,
}

/// Contents of a 3DGS PLY.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct PlyData {
    pub gaussians: Gaussians,
    /// SH degree present in the file (0..=3); higher coefficients were set to zero.
    pub sh_degree: u32,
    pub instances: Option<Instances>,
}

/// Property names of the standard layout, in file order (62 floats).
fn standard_names() -> Vec<String> {
    let mut v: Vec<String> = ["x", "y", "z", "nx", "ny", "nz"].iter().map(|s| s.to_string()).collect();
    v.extend((0..3).map(|c| format!("f_dc_{c}")));
    v.extend((0..45).map(|j| format!("f_rest_{j}")));
    v.push("opacity".into());
    v.extend((0..3).map(|j| format!("scale_{j}")));
    v.extend((0..4).map(|j| format!("rot_{j}")));
    v
}

/// Standard-order values of Gaussian `i` (62 floats).
fn standard_values(g: &Gaussians, i: usize, out: &mut [f32; 62]) {
    out[0..3].copy_from_slice(&g.positions[3 * i..3 * i + 3]);
    out[3..6].fill(0.0);
    let sh = &g.sh[SH_STRIDE * i..SH_STRIDE * (i + 1)];
    out[6..9].copy_from_slice(&sh[0..3]);
    for c in 0..3 {
        for k in 1..16 {
            out[9 + c * 15 + (k - 1)] = sh[3 * k + c];
        }
    }
    out[54] = g.opacity_logits[i];
    out[55..58].copy_from_slice(&g.log_scales[3 * i..3 * i + 3]);
    out[58..62].copy_from_slice(&g.rotations[4 * i..4 * i + 4]);
}

/// The header this module writes.
fn header(n: usize, instance: Option<InstanceType>) -> String {
    let mut h = format!("ply\nformat binary_little_endian 1.0\nelement vertex {n}\n");
    for name in standard_names() {
        h.push_str(&format!("property float {name}\n"));
    }
    match instance {
        Some(InstanceType::U32) => h.push_str("property uint instance\n"),
        Some(InstanceType::F32) => h.push_str("property float instance\n"),
        None => {}
    }
    h.push_str("end_header\n");
    h
}

/// Writes `g` (and optional instance labels) as a standard 3DGS PLY.
pub fn write_ply<W: Write>(mut w: W, g: &Gaussians, instances: Option<&Instances>) -> Result<(), PlyError> {
    g.validate().map_err(|err| PlyError::Model { err })?;
    let n = g.len();
    if let Some(inst) = instances {
        if inst.labels.len() != n {
            return Err(PlyError::InstanceCount { expected: n, found: inst.labels.len() });
        }
        if inst.ty == InstanceType::F32 {
            if let Some(v) = inst.labels.iter().position(|&l| l > 1 << 24) {
                return Err(PlyError::BadInstance { vertex: v, value: inst.labels[v] as f32 });
            }
        }
    }
    let names = standard_names();
    w.write_all(header(n, instances.map(|i| i.ty)).as_bytes())?;
    let mut vals = [0.0f32; 62];
    let mut buf = Vec::with_capacity(4096 * 63 * 4);
    for i in 0..n {
        standard_values(g, i, &mut vals);
        if let Some(k) = vals.iter().position(|v| !v.is_finite()) {
            return Err(PlyError::NonFinite { vertex: i, property: names[k].clone(), value: vals[k] });
        }
        for v in vals {
            buf.extend_from_slice(&v.to_le_bytes());
        }
        if let Some(inst) = instances {
            let l = inst.labels[i];
            match inst.ty {
                InstanceType::U32 => buf.extend_from_slice(&l.to_le_bytes()),
                InstanceType::F32 => buf.extend_from_slice(&(l as f32).to_le_bytes()),
            }
        }
        if buf.len() >= 4096 * 62 * 4 {
            w.write_all(&buf)?;
            buf.clear();
        }
    }
    w.write_all(&buf)?;
    w.flush()?;
    Ok(())
}

/// Writes a PLY file atomically (temp file, fsync, rename); errors name the file.
pub fn save_ply(
    path: impl AsRef<Path>,
    g: &Gaussians,
    instances: Option<&Instances>,
) -> Result<(), PlyError> {
    let path = path.as_ref();
    let wrap = |err: PlyError| PlyError::File { path: path.to_path_buf(), err: Box::new(err) };
    let mut bytes = Vec::new();
    write_ply(&mut bytes, g, instances).map_err(wrap)?;
    // StoreError already names the file.
    write_atomic(path, &bytes).map_err(|err| PlyError::Store { err })
}

/// Reads a PLY file; errors name the file.
pub fn load_ply(path: impl AsRef<Path>) -> Result<PlyData, PlyError> {
    let path = path.as_ref();
    let wrap = |err: PlyError| PlyError::File { path: path.to_path_buf(), err: Box::new(err) };
    let f = std::fs::File::open(path).map_err(|e| wrap(e.into()))?;
    read_ply(io::BufReader::with_capacity(1 << 20, f)).map_err(wrap)
}

struct Prop {
    name: String,
    ty: Scalar,
    offset: usize,
}

struct Header {
    vertices: u64,
    stride: usize,
    props: Vec<Prop>,
}

/// The common PLY header ([`wheat3dgs_core::store::ply_header`]) checked for what a 3DGS file
/// may hold: binary little endian 1.0, one `vertex` element of unique scalar properties, other
/// elements only when empty.
fn parse_header<R: BufRead>(r: &mut R) -> Result<Header, PlyError> {
    let h = ply_header::Header::read(r, MAX_HEADER_BYTES).map_err(|e| match e {
        HeaderError::Io(err) => PlyError::Io { err },
        HeaderError::NotPly { found } => PlyError::NotPly { found },
        HeaderError::Line { line, msg } => PlyError::Header { line, msg },
    })?;
    if h.format_text != "binary_little_endian 1.0" {
        return Err(PlyError::Format { found: h.format_text });
    }
    let err = |line: usize, msg: String| PlyError::Header { line, msg };
    let mut vertex: Option<&ply_header::Element> = None;
    for el in &h.elements {
        if el.name == "vertex" {
            if vertex.is_some() {
                return Err(err(el.line, "expected one `vertex` element, found a second".into()));
            }
            vertex = Some(el);
        } else if el.count != 0 {
            return Err(err(
                el.line,
                format!(
                    "expected only element `vertex`, found element `{}` with {} entries",
                    el.name, el.count
                ),
            ));
        }
    }
    let Some(v) = vertex else {
        return Err(err(h.lines, "expected an `element vertex` line, found none".into()));
    };
    let mut props: Vec<Prop> = Vec::with_capacity(v.props.len());
    let mut offset = 0;
    for p in &v.props {
        if p.list.is_some() {
            return Err(err(
                p.line,
                format!("expected scalar vertex properties, found list property `{}`", p.name),
            ));
        }
        if props.iter().any(|q| q.name == p.name) {
            return Err(err(p.line, format!("property `{}` declared twice", p.name)));
        }
        props.push(Prop { name: p.name.clone(), ty: p.ty, offset });
        offset += p.ty.size();
    }
    Ok(Header { vertices: v.count, stride: offset, props })
}

/// Reads bytes until `buf` is full or the reader ends; returns the number read.
fn read_full<R: Read>(r: &mut R, buf: &mut [u8]) -> io::Result<usize> {
    let mut filled = 0;
    while filled < buf.len() {
        match r.read(&mut buf[filled..]) {
            Ok(0) => break,
            Ok(n) => filled += n,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(filled)
}

/// Reads a standard 3DGS PLY (see the module docs for what is accepted).
pub fn read_ply<R: BufRead>(mut r: R) -> Result<PlyData, PlyError> {
    let h = parse_header(&mut r)?;
    let by_name: HashMap<&str, &Prop> = h.props.iter().map(|p| (p.name.as_str(), p)).collect();
    let float = |name: &str| -> Result<usize, PlyError> {
        let p = by_name.get(name).ok_or_else(|| PlyError::MissingProperty { name: name.to_string() })?;
        if p.ty != Scalar::F32 {
            return Err(PlyError::WrongType {
                name: name.to_string(),
                expected: "float",
                found: p.ty.name().into(),
            });
        }
        Ok(p.offset)
    };
    // SH rest coefficients present.
    let n_rest = h.props.iter().filter(|p| p.name.starts_with("f_rest_")).count();
    if ![0, 9, 24, 45].contains(&n_rest) {
        return Err(PlyError::ShCount { found: n_rest });
    }
    let m = n_rest / 3;
    let sh_degree = match m {
        0 => 0,
        3 => 1,
        8 => 2,
        _ => 3,
    };
    // (offset, destination) pairs for every float read; destinations index a 59-float record:
    // 0..3 position, 3..51 sh, 51 opacity, 52..55 log scale, 55..59 rotation.
    let mut fields: Vec<(usize, usize, String)> = Vec::new();
    let mut need = |name: String, dst: usize| -> Result<(), PlyError> {
        let off = float(&name)?;
        fields.push((off, dst, name));
        Ok(())
    };
    for (a, n) in ["x", "y", "z"].iter().enumerate() {
        need(n.to_string(), a)?;
    }
    for c in 0..3 {
        need(format!("f_dc_{c}"), 3 + c)?;
    }
    for c in 0..3 {
        for k in 1..=m {
            need(format!("f_rest_{}", c * m + k - 1), 3 + 3 * k + c)?;
        }
    }
    need("opacity".into(), 51)?;
    for j in 0..3 {
        need(format!("scale_{j}"), 52 + j)?;
    }
    for j in 0..4 {
        need(format!("rot_{j}"), 55 + j)?;
    }
    let instance = match by_name.get("instance") {
        None => None,
        Some(p) => match p.ty {
            Scalar::U32 => Some((p.offset, InstanceType::U32)),
            Scalar::F32 => Some((p.offset, InstanceType::F32)),
            other => {
                return Err(PlyError::WrongType {
                    name: "instance".into(),
                    expected: "uint or float",
                    found: other.name().into(),
                })
            }
        },
    };

    let stride = h.stride;
    let total_bytes = h.vertices.saturating_mul(stride as u64);
    let mut g = Gaussians::default();
    let cap = h.vertices.min(1 << 16) as usize; // grows as data arrives; a lying header cannot force a huge allocation
    g.reserve(cap);
    let mut labels: Vec<u32> = Vec::with_capacity(if instance.is_some() { cap } else { 0 });
    const CHUNK: u64 = 4096;
    let mut buf = vec![0u8; (CHUNK as usize) * stride.max(1)];
    let mut done: u64 = 0;
    let mut rec = [0.0f32; 59];
    let f32_at = |b: &[u8], off: usize| f32::from_le_bytes([b[off], b[off + 1], b[off + 2], b[off + 3]]);
    while done < h.vertices {
        let count = (h.vertices - done).min(CHUNK);
        let want = count as usize * stride;
        let got = read_full(&mut r, &mut buf[..want])?;
        if got < want {
            let found = done * stride as u64 + got as u64;
            return Err(PlyError::Truncated {
                expected: h.vertices,
                stride,
                vertex: found / stride.max(1) as u64,
                found,
                bytes: total_bytes,
            });
        }
        for v in 0..count as usize {
            let vb = &buf[v * stride..(v + 1) * stride];
            let vertex = (done as usize) + v;
            rec.fill(0.0);
            for (off, dst, name) in &fields {
                let x = f32_at(vb, *off);
                if !x.is_finite() {
                    return Err(PlyError::NonFinite { vertex, property: name.clone(), value: x });
                }
                rec[*dst] = x;
            }
            g.positions.extend_from_slice(&rec[0..3]);
            g.sh.extend_from_slice(&rec[3..51]);
            g.opacity_logits.push(rec[51]);
            g.log_scales.extend_from_slice(&rec[52..55]);
            g.rotations.extend_from_slice(&rec[55..59]);
            if let Some((off, ty)) = instance {
                let l = match ty {
                    InstanceType::U32 => u32::from_le_bytes([vb[off], vb[off + 1], vb[off + 2], vb[off + 3]]),
                    InstanceType::F32 => {
                        let x = f32_at(vb, off);
                        if !(x.is_finite()
                            && x.fract() == 0.0
                            && !x.is_sign_negative()
                            && x <= (1 << 24) as f32)
                        {
                            return Err(PlyError::BadInstance { vertex, value: x });
                        }
                        x as u32
                    }
                };
                labels.push(l);
            }
        }
        done += count;
    }
    let extra = io::copy(&mut r, &mut io::sink())?;
    if extra > 0 {
        return Err(PlyError::TrailingData { expected: h.vertices, stride, extra });
    }
    Ok(PlyData { gaussians: g, sh_degree, instances: instance.map(|(_, ty)| Instances { labels, ty }) })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_model(n: usize, seed: u64) -> Gaussians {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut g = Gaussians::with_len(n);
        for v in g
            .positions
            .iter_mut()
            .chain(g.log_scales.iter_mut())
            .chain(g.rotations.iter_mut())
            .chain(g.opacity_logits.iter_mut())
            .chain(g.sh.iter_mut())
        {
            *v = rng.gen_range(-3.0..3.0);
        }
        // Values whose bits a lossy path would change.
        g.positions[0] = -0.0;
        g.positions[1] = f32::from_bits(1); // smallest subnormal
        g.sh[7] = f32::MAX;
        g.opacity_logits[n - 1] = f32::MIN_POSITIVE;
        g
    }

    fn bits(v: &[f32]) -> Vec<u32> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    fn assert_bit_equal(a: &Gaussians, b: &Gaussians) {
        assert_eq!(bits(&a.positions), bits(&b.positions));
        assert_eq!(bits(&a.log_scales), bits(&b.log_scales));
        assert_eq!(bits(&a.rotations), bits(&b.rotations));
        assert_eq!(bits(&a.opacity_logits), bits(&b.opacity_logits));
        assert_eq!(bits(&a.sh), bits(&b.sh));
    }

    #[test]
    fn round_trip_is_bit_exact() {
        let g = random_model(37, 1);
        for inst in [
            None,
            Some(Instances { labels: (0..37).map(|i| i * 1000).collect(), ty: InstanceType::U32 }),
            Some(Instances { labels: (0..37).map(|i| i % 5).collect(), ty: InstanceType::F32 }),
        ] {
            let mut bytes = Vec::new();
            write_ply(&mut bytes, &g, inst.as_ref()).unwrap();
            let back = read_ply(bytes.as_slice()).unwrap();
            assert_bit_equal(&g, &back.gaussians);
            assert_eq!(back.sh_degree, 3);
            assert_eq!(back.instances, inst);
            let mut again = Vec::new();
            write_ply(&mut again, &back.gaussians, back.instances.as_ref()).unwrap();
            assert_eq!(bytes, again, "second write differs");
        }
    }

    #[test]
    fn header_is_the_standard_layout() {
        let mut bytes = Vec::new();
        write_ply(&mut bytes, &random_model(2, 2), None).unwrap();
        let text =
            String::from_utf8_lossy(&bytes[..bytes.windows(11).position(|w| w == b"end_header\n").unwrap()]);
        let props: Vec<&str> = text.lines().filter_map(|l| l.strip_prefix("property float ")).collect();
        assert_eq!(props.len(), 62);
        assert_eq!(&props[..9], &["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]);
        assert_eq!(props[9], "f_rest_0");
        assert_eq!(props[53], "f_rest_44");
        assert_eq!(
            &props[54..],
            &["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
        );
        assert!(text.starts_with("ply\nformat binary_little_endian 1.0\nelement vertex 2\n"));
        let header_len = text.len() + 11;
        assert_eq!(bytes.len(), header_len + 2 * 62 * 4);
    }

    #[test]
    fn save_and_load_files_atomically() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("result/gaussians.ply");
        let g = random_model(5, 3);
        save_ply(&p, &g, None).unwrap();
        let back = load_ply(&p).unwrap();
        assert_bit_equal(&g, &back.gaussians);
        let e = load_ply(dir.path().join("missing.ply")).unwrap_err().to_string();
        assert!(e.contains("missing.ply: I/O error"), "{e}");
    }

    /// A file with custom properties (name, type) and `n` vertices whose float values are
    /// `value(vertex, property index)`.
    fn custom_file(props: &[(&str, &str)], n: usize, value: impl Fn(usize, usize) -> f32) -> Vec<u8> {
        let mut h = format!("ply\nformat binary_little_endian 1.0\ncomment test\nelement vertex {n}\n");
        for (name, ty) in props {
            h.push_str(&format!("property {ty} {name}\n"));
        }
        h.push_str("end_header\n");
        let mut b = h.into_bytes();
        for v in 0..n {
            for (k, (_, ty)) in props.iter().enumerate() {
                match *ty {
                    "float" => b.extend_from_slice(&value(v, k).to_le_bytes()),
                    "uint" => b.extend_from_slice(&(value(v, k) as u32).to_le_bytes()),
                    "uchar" => b.push(value(v, k) as u8),
                    "double" => b.extend_from_slice(&(value(v, k) as f64).to_le_bytes()),
                    other => panic!("test helper: type {other}"),
                }
            }
        }
        b
    }

    fn names_for_degree(m: usize) -> Vec<String> {
        let mut v: Vec<String> = ["x", "y", "z"].iter().map(|s| s.to_string()).collect();
        v.extend((0..3).map(|c| format!("f_dc_{c}")));
        v.extend((0..3 * m).map(|j| format!("f_rest_{j}")));
        v.push("opacity".into());
        v.extend((0..3).map(|j| format!("scale_{j}")));
        v.extend((0..4).map(|j| format!("rot_{j}")));
        v
    }

    #[test]
    fn lower_sh_degrees_map_channel_major_rest_coefficients() {
        for (m, degree) in [(0usize, 0u32), (3, 1), (8, 2)] {
            let names = names_for_degree(m);
            let props: Vec<(&str, &str)> = names.iter().map(|n| (n.as_str(), "float")).collect();
            // Value encodes (vertex, property index).
            let bytes = custom_file(&props, 3, |v, k| (100 * v + k) as f32);
            let d = read_ply(bytes.as_slice()).unwrap();
            assert_eq!(d.sh_degree, degree);
            let g = &d.gaussians;
            assert_eq!(g.len(), 3);
            for v in 0..3 {
                let sh = &g.sh[SH_STRIDE * v..SH_STRIDE * (v + 1)];
                let idx = |name: &str| names.iter().position(|n| n == name).unwrap();
                for c in 0..3 {
                    assert_eq!(sh[c], (100 * v + idx(&format!("f_dc_{c}"))) as f32);
                    for k in 1..16 {
                        let want = if k <= m {
                            (100 * v + idx(&format!("f_rest_{}", c * m + k - 1))) as f32
                        } else {
                            0.0
                        };
                        assert_eq!(sh[3 * k + c], want, "m={m} v={v} k={k} c={c}");
                    }
                }
                assert_eq!(g.opacity_logits[v], (100 * v + idx("opacity")) as f32);
                assert_eq!(g.rotations[4 * v + 3], (100 * v + idx("rot_3")) as f32);
            }
        }
    }

    #[test]
    fn extra_properties_any_order_and_empty_elements_are_accepted() {
        let mut names = names_for_degree(15);
        names.reverse();
        let mut props: Vec<(&str, &str)> = names.iter().map(|n| (n.as_str(), "float")).collect();
        props.insert(3, ("red", "uchar"));
        props.push(("extra", "double"));
        let mut bytes = custom_file(&props, 2, |v, k| (v + k) as f32);
        // An empty face element after the vertices (some exporters write one).
        let pos = bytes.windows(11).position(|w| w == b"end_header\n").unwrap();
        bytes.splice(pos..pos, b"element face 0\nproperty list uchar int vertex_indices\n".iter().copied());
        let d = read_ply(bytes.as_slice()).unwrap();
        assert_eq!(d.gaussians.len(), 2);
        let x_idx = props.iter().position(|p| p.0 == "x").unwrap();
        assert_eq!(d.gaussians.positions[3], (1 + x_idx) as f32);
    }

    #[test]
    fn malformed_files_are_refused_with_one_line_errors() {
        let good = {
            let mut b = Vec::new();
            write_ply(&mut b, &random_model(4, 4), None).unwrap();
            b
        };
        let header_end = good.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
        let replace = |from: &str, to: &str| -> Vec<u8> {
            let text = String::from_utf8_lossy(&good[..header_end]).replacen(from, to, 1);
            let mut b = text.into_bytes();
            b.extend_from_slice(&good[header_end..]);
            b
        };
        let mut cases: Vec<(&str, Vec<u8>, &str)> = vec![
            ("not a ply", b"solid cube\nfacet".to_vec(), "not a PLY file: expected first line `ply`, found \"solid cube\""),
            (
                "ascii",
                replace("binary_little_endian 1.0", "ascii 1.0"),
                "expected `binary_little_endian 1.0`, found `ascii 1.0`",
            ),
            ("missing", replace("property float rot_2\n", ""), "missing property `rot_2`"),
            (
                "wrong type",
                replace("property float opacity", "property double opacity"),
                "property `opacity`: expected type float, found double",
            ),
            (
                "sh count",
                replace("property float f_rest_44\n", ""),
                "expected 0, 9, 24 or 45 `f_rest_*` properties (SH degree 0..3), found 44",
            ),
            ("bad type", replace("property float nx", "property half nx"), "expected a PLY scalar type, found `half`"),
            (
                "list",
                replace("property float nx", "property list uchar int nx"),
                "expected scalar vertex properties, found list property `nx`",
            ),
            ("no end", good[..header_end - 11].to_vec(), "expected `end_header`, found end of file"),
            (
                "other element",
                replace("end_header", "element face 3\nend_header"),
                "expected only element `vertex`, found element `face` with 3 entries",
            ),
            (
                "truncated",
                good[..good.len() - 10].to_vec(),
                "truncated vertex data: header declares 4 vertices of 248 bytes, file ends in vertex 3 after 982 of 992 bytes",
            ),
            (
                "count mismatch",
                replace("element vertex 4", "element vertex 3"),
                "vertex count mismatch: header declares 3 vertices of 248 bytes, found 248 bytes after them",
            ),
            ("bad count", replace("element vertex 4", "element vertex four"), "expected an element count, found `four`"),
        ];
        let mut dup = replace("property float nz\n", "property float nz\nproperty float nz\n");
        dup.truncate(dup.len());
        cases.push(("duplicate", dup, "property `nz` declared twice"));
        for (what, bytes, want) in cases {
            let e = read_ply(bytes.as_slice()).unwrap_err().to_string();
            assert!(e.contains(want), "{what}: got `{e}`, expected `{want}`");
            assert!(!e.contains('\n'), "{what}: multi-line error `{e}`");
        }
    }

    #[test]
    fn non_finite_values_are_rejected_naming_the_vertex() {
        let g = random_model(6, 5);
        let mut bytes = Vec::new();
        write_ply(&mut bytes, &g, None).unwrap();
        let header_end = bytes.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
        // Vertex 4, property scale_1 (index 56 of 62).
        let off = header_end + 4 * 62 * 4 + 56 * 4;
        bytes[off..off + 4].copy_from_slice(&f32::NAN.to_le_bytes());
        let e = read_ply(bytes.as_slice()).unwrap_err().to_string();
        assert_eq!(e, "vertex 4: property `scale_1` is not finite (found NaN)");
        // Infinity in an SH rest coefficient.
        let off = header_end + 2 * 62 * 4 + 20 * 4;
        bytes[off..off + 4].copy_from_slice(&f32::INFINITY.to_le_bytes());
        let e = read_ply(bytes.as_slice()).unwrap_err().to_string();
        assert_eq!(e, "vertex 2: property `f_rest_11` is not finite (found inf)");
        // Writing refuses them too.
        let mut bad = g.clone();
        bad.rotations[4 * 3 + 1] = f32::NEG_INFINITY;
        let e = write_ply(&mut Vec::new(), &bad, None).unwrap_err().to_string();
        assert_eq!(e, "vertex 3: property `rot_1` is not finite (found -inf)");
        // A fractional float instance label.
        let inst = Instances { labels: vec![0; 6], ty: InstanceType::F32 };
        let mut b = Vec::new();
        write_ply(&mut b, &g, Some(&inst)).unwrap();
        let he = b.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
        let off = he + 63 * 4 + 62 * 4;
        b[off..off + 4].copy_from_slice(&2.5f32.to_le_bytes());
        let e = read_ply(b.as_slice()).unwrap_err().to_string();
        assert!(e.contains("vertex 1: instance label expected an integer"), "{e}");
    }
}
