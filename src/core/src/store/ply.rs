//! Point-cloud files of x y z points: PLY (write binary little-endian; read binary little- or
//! big-endian and ASCII) and whitespace/comma separated `.txt` / `.xyz` files.
//!
//! Used for ground-truth head samples (`gt/heads/<id>.ply`) and per-head point clouds
//! (`heads/<id>.ply`). Written files hold one `vertex` element with `float x y z`, the layout
//! every PLY reader (Open3D, CloudCompare, MeshLab, plyfile) opens. Readers take `x y z` of any
//! numeric type from the `vertex` element and skip every other element and property.

use std::path::Path;

use super::atomic::{read_bytes, write_atomic};
use super::error::{Result, StoreError};
use super::ply_header::{Element, Format, Header, HeaderError};

/// Bytes of a binary little-endian PLY holding `points` as `float x y z`.
pub fn ply_points_bytes(points: &[[f32; 3]]) -> Vec<u8> {
    let header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment wheat3dgs point samples, metres\nelement vertex {}\n\
         property float x\nproperty float y\nproperty float z\nend_header\n",
        points.len()
    );
    let mut b = Vec::with_capacity(header.len() + 12 * points.len());
    b.extend_from_slice(header.as_bytes());
    for p in points {
        for v in p {
            b.extend_from_slice(&v.to_le_bytes());
        }
    }
    b
}

/// Writes `points` as a binary little-endian PLY, atomically.
pub fn write_ply_points(path: impl AsRef<Path>, points: &[[f32; 3]]) -> Result<()> {
    write_atomic(path, &ply_points_bytes(points))
}

/// Reads x y z points from a PLY file, or from a `.txt` / `.xyz` file (by extension, see
/// [`read_xyz_points`]).
pub fn read_ply_points(path: impl AsRef<Path>) -> Result<Vec<[f32; 3]>> {
    let path = path.as_ref();
    let ext = path.extension().map(|e| e.to_string_lossy().to_ascii_lowercase());
    if matches!(ext.as_deref(), Some("txt" | "xyz")) {
        return read_xyz_points(path);
    }
    let bytes = read_bytes(path)?;
    parse_ply(path, &bytes)
}

/// Reads a text point file: one point per line, the first three numbers of the line (separated by
/// whitespace, commas or semicolons) are x y z, further columns are ignored; blank lines and
/// lines starting with `#` or `//` are skipped.
pub fn read_xyz_points(path: impl AsRef<Path>) -> Result<Vec<[f32; 3]>> {
    let path = path.as_ref();
    let text = super::atomic::read_text(path)?;
    let mut points = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') || line.starts_with("//") {
            continue;
        }
        let toks: Vec<&str> = line
            .split(|c: char| c.is_whitespace() || c == ',' || c == ';')
            .filter(|t| !t.is_empty())
            .collect();
        if toks.len() < 3 {
            return Err(StoreError::line(
                path,
                i + 1,
                format!("expected at least 3 numbers x y z, found {}", toks.len()),
            ));
        }
        let mut p = [0f32; 3];
        for (k, t) in toks[..3].iter().enumerate() {
            p[k] = t.parse().map_err(|_| {
                StoreError::line(
                    path,
                    i + 1,
                    format!("{}: expected a number, found {t:?}", ["x", "y", "z"][k]),
                )
            })?;
        }
        points.push(p);
    }
    Ok(points)
}

/// Indices of the scalar `x`, `y`, `z` properties of the vertex element.
fn xyz_indices(path: &Path, el: &Element) -> Result<[usize; 3]> {
    let mut idx = [0; 3];
    for (k, axis) in ["x", "y", "z"].iter().enumerate() {
        idx[k] = el.props.iter().position(|p| p.name == *axis && p.list.is_none()).ok_or_else(|| {
            StoreError::invalid(path, format!("PLY element vertex has no scalar property {axis}"))
        })?;
    }
    Ok(idx)
}

fn parse_ply(path: &Path, bytes: &[u8]) -> Result<Vec<[f32; 3]>> {
    let header = Header::read(&mut &bytes[..], bytes.len()).map_err(|e| match e {
        HeaderError::Line { line, msg } => StoreError::line(path, line, msg),
        other => StoreError::invalid(path, other),
    })?;
    let (format, elements, body, header_lines) = (header.format, header.elements, header.bytes, header.lines);
    let vi = elements
        .iter()
        .position(|e| e.name == "vertex")
        .ok_or_else(|| StoreError::invalid(path, "PLY file has no vertex element"))?;
    let xyz = xyz_indices(path, &elements[vi])?;
    match format {
        Format::Ascii => parse_ascii_body(path, &bytes[body..], header_lines, &elements, vi, xyz),
        Format::BinaryLe | Format::BinaryBe => {
            parse_binary_body(path, bytes, body, &elements, vi, xyz, format == Format::BinaryLe)
        }
    }
}

fn parse_binary_body(
    path: &Path,
    bytes: &[u8],
    mut pos: usize,
    elements: &[Element],
    vi: usize,
    xyz: [usize; 3],
    le: bool,
) -> Result<Vec<[f32; 3]>> {
    let truncated = |pos: usize, what: &str| {
        StoreError::invalid(
            path,
            format!("truncated: {what} at byte {pos}, the file has {} bytes", bytes.len()),
        )
    };
    let mut out = Vec::new();
    // Every element is read, those after the vertices too, so that a file holding more than
    // its header declares is refused rather than read in part.
    for (ei, el) in elements.iter().enumerate() {
        // Fixed-size records need at least this many bytes; check before allocating.
        let min: usize = el.props.iter().map(|p| p.list.map_or(p.ty.size(), |c| c.size())).sum();
        let count = usize::try_from(el.count).unwrap_or(usize::MAX);
        if count.checked_mul(min).is_none_or(|n| n > bytes.len() - pos) {
            return Err(truncated(pos, &format!("{} {} records", el.count, el.name)));
        }
        if ei == vi {
            out.reserve(count);
        }
        for _ in 0..count {
            let mut p = [0f32; 3];
            for (pi, prop) in el.props.iter().enumerate() {
                if let Some(ct) = prop.list {
                    let cb = bytes.get(pos..pos + ct.size()).ok_or_else(|| truncated(pos, "list count"))?;
                    let n = ct.read(cb, le);
                    if !(n >= 0.0 && n.fract() == 0.0) {
                        return Err(StoreError::invalid(
                            path,
                            format!("list {} at byte {pos} has count {n}", prop.name),
                        ));
                    }
                    pos += ct.size();
                    let len = (n as usize).checked_mul(prop.ty.size()).filter(|&l| l <= bytes.len() - pos);
                    pos += len.ok_or_else(|| truncated(pos, &format!("list {}", prop.name)))?;
                } else {
                    let sz = prop.ty.size();
                    let b = bytes
                        .get(pos..pos + sz)
                        .ok_or_else(|| truncated(pos, &format!("property {}", prop.name)))?;
                    if ei == vi {
                        if let Some(k) = xyz.iter().position(|&i| i == pi) {
                            p[k] = prop.ty.read(b, le) as f32;
                        }
                    }
                    pos += sz;
                }
            }
            if ei == vi {
                out.push(p);
            }
        }
    }
    if pos != bytes.len() {
        let msg = format!(
            "{}, which end at byte {pos}, but the file has {} bytes ({} more)",
            declared(elements),
            bytes.len(),
            bytes.len() - pos
        );
        return Err(StoreError::invalid(path, msg));
    }
    Ok(out)
}

/// What the header declares, for the error of a file that holds more (`1200 vertex, 0 face records`).
fn declared(elements: &[Element]) -> String {
    let els: Vec<String> = elements.iter().map(|e| format!("{} {}", e.count, e.name)).collect();
    format!("the header declares {} records", els.join(", "))
}

fn parse_ascii_body(
    path: &Path,
    body: &[u8],
    header_lines: usize,
    elements: &[Element],
    vi: usize,
    xyz: [usize; 3],
) -> Result<Vec<[f32; 3]>> {
    let text =
        std::str::from_utf8(body).map_err(|_| StoreError::invalid(path, "ASCII PLY body is not text"))?;
    let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty());
    let mut out = Vec::new();
    for (ei, el) in elements.iter().enumerate() {
        for r in 0..el.count {
            let Some((li, line)) = lines.next() else {
                return Err(StoreError::invalid(
                    path,
                    format!("truncated: element {} has {} records, found {r}", el.name, el.count),
                ));
            };
            if ei != vi {
                continue;
            }
            let ln = header_lines + li + 1;
            let toks: Vec<&str> = line.split_whitespace().collect();
            let mut t = 0;
            let mut p = [0f32; 3];
            for (pi, prop) in el.props.iter().enumerate() {
                let tok = |t: usize| {
                    toks.get(t)
                        .copied()
                        .ok_or_else(|| StoreError::line(path, ln, format!("vertex {r} has too few values")))
                };
                if prop.list.is_some() {
                    let n: usize = tok(t)?.parse().map_err(|_| {
                        StoreError::line(path, ln, format!("list {} count is not an integer", prop.name))
                    })?;
                    t += 1 + n;
                } else {
                    if let Some(k) = xyz.iter().position(|&i| i == pi) {
                        let s = tok(t)?;
                        p[k] = s.parse().map_err(|_| {
                            StoreError::line(
                                path,
                                ln,
                                format!("{}: expected a number, found {s:?}", prop.name),
                            )
                        })?;
                    }
                    t += 1;
                }
            }
            out.push(p);
        }
    }
    let extra = lines.count();
    if extra > 0 {
        return Err(StoreError::invalid(
            path,
            format!("{}, but the body has {extra} more non-empty lines", declared(elements)),
        ));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Vec<[f32; 3]> {
        vec![[0.0, 1.5, -2.25], [1.0 / 3.0, 1e-7, 1e7], [-0.0, f32::MIN_POSITIVE, 0.123_456_79]]
    }

    #[test]
    fn binary_ply_round_trip_is_exact_and_standard() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("7.ply");
        write_ply_points(&p, &sample()).unwrap();
        let back = read_ply_points(&p).unwrap();
        let bits = |v: &[[f32; 3]]| v.iter().flatten().map(|f| f.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&back), bits(&sample()));
        let bytes = std::fs::read(&p).unwrap();
        let header = "ply\nformat binary_little_endian 1.0\ncomment wheat3dgs point samples, metres\n\
                      element vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n";
        assert!(bytes.starts_with(header.as_bytes()));
        assert_eq!(bytes.len(), header.len() + 3 * 12);
        assert!(read_ply_points(dir.path().join("none.ply")).is_err());
        write_ply_points(&p, &[]).unwrap();
        assert_eq!(read_ply_points(&p).unwrap(), Vec::<[f32; 3]>::new());
    }

    #[test]
    fn ascii_ply_with_extra_elements_and_properties() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.ply");
        let text = "ply\r\nformat ascii 1.0\r\ncomment made by hand\r\nelement camera 1\r\nproperty float view_px\r\n\
                    element vertex 2\r\nproperty uchar red\r\nproperty double z\r\nproperty list uchar int idx\r\n\
                    property float y\r\nproperty float x\r\nelement face 1\r\nproperty list uchar int vertex_indices\r\n\
                    end_header\r\n0.5\r\n255 3.5 2 7 8 2.5 1.5\r\n0 -1 0 -2 -3\r\n3 0 1 1\r\n";
        std::fs::write(&p, text).unwrap();
        assert_eq!(read_ply_points(&p).unwrap(), vec![[1.5, 2.5, 3.5], [-3.0, -2.0, -1.0]]);
    }

    #[test]
    fn binary_big_endian_with_doubles_and_a_preceding_list_element() {
        let mut b = b"ply\nformat binary_big_endian 1.0\nelement meta 2\nproperty list uchar ushort v\n\
                      element vertex 2\nproperty double x\nproperty double y\nproperty double z\nproperty uchar a\nend_header\n"
            .to_vec();
        for n in [1u8, 3] {
            b.push(n);
            for i in 0..n {
                b.extend_from_slice(&u16::from(i).to_be_bytes());
            }
        }
        for (v, a) in [([1.0f64, 2.0, 3.0], 9u8), ([-4.0, 0.5, 0.25], 1)] {
            for x in v {
                b.extend_from_slice(&x.to_be_bytes());
            }
            b.push(a);
        }
        assert_eq!(parse_ply(Path::new("b.ply"), &b).unwrap(), vec![[1.0, 2.0, 3.0], [-4.0, 0.5, 0.25]]);
        let msg = parse_ply(Path::new("b.ply"), &b[..b.len() - 1]).unwrap_err().to_string();
        assert!(msg.contains("b.ply: truncated"), "{msg}");
    }

    #[test]
    fn xyz_text_files() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("h.txt");
        std::fs::write(&p, "# x y z\n0.1 0.2 0.3\n\n1,2,3,255,0,0\n-1;-2;-3\n").unwrap();
        assert_eq!(read_ply_points(&p).unwrap(), vec![[0.1, 0.2, 0.3], [1.0, 2.0, 3.0], [-1.0, -2.0, -3.0]]);
        std::fs::write(&p, "0.1 0.2 0.3\n0.1 0.2\n").unwrap();
        let msg = read_ply_points(&p).unwrap_err().to_string();
        assert!(msg.contains("h.txt line 2: expected at least 3 numbers"), "{msg}");
        std::fs::write(&p, "0.1 zz 0.3\n").unwrap();
        let msg = read_ply_points(&p).unwrap_err().to_string();
        assert!(msg.contains("h.txt line 1: y: expected a number, found \"zz\""), "{msg}");
    }

    #[test]
    fn malformed_ply_files_are_rejected_with_reason() {
        let cases: [(&[u8], &str); 8] = [
            (b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n\0\0\0\0\0\0\0\0\0\0\0\0\0\0\0\0", "declares 1 vertex records, which end at byte 127, but the file has 131 bytes (4 more)"),
            (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n4 5 6\n", "declares 1 vertex records, but the body has 1 more non-empty lines"),
            (b"ply\nformat binary_little_endian 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int v\nend_header\n\x05\0\0\0\0", "truncated: list v"),
            (b"plx\n", "not a PLY file"),
            (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n", "no scalar property z"),
            (b"ply\nformat binary_little_endian 1.0\nelement vertex 1000000\nproperty float x\nproperty float y\nproperty float z\nend_header\n", "truncated: 1000000 vertex records"),
            (b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n", "element vertex has 2 records, found 1"),
            (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 q 3\n", "m.ply line 8: y: expected a number, found \"q\""),
        ];
        for (bytes, fragment) in cases {
            let msg = parse_ply(Path::new("m.ply"), bytes).unwrap_err().to_string();
            assert!(msg.contains("m.ply") && msg.contains(fragment), "expected {fragment:?} in {msg:?}");
        }
    }
}
