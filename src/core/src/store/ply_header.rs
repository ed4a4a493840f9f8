//! The PLY header, parsed one way for every PLY reader of the workspace (point clouds here in
//! [`super::ply`], 3DGS models in `wheat3dgs_splat::ply`): magic line, format, elements with
//! their scalar and list properties, comments; read from any `BufRead` up to a byte limit, so
//! a reader can stream the body after it. What a reader accepts (formats, elements, property
//! types) is its own check on the parsed [`Header`].

use std::io::{self, BufRead, Read};

/// Encoding of the body.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    Ascii,
    BinaryLe,
    BinaryBe,
}

/// Scalar property types of PLY.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    /// The type of a header name (`float`, `float32`, `uchar`, ...).
    pub fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "char" | "int8" => Self::I8,
            "uchar" | "uint8" => Self::U8,
            "short" | "int16" => Self::I16,
            "ushort" | "uint16" => Self::U16,
            "int" | "int32" => Self::I32,
            "uint" | "uint32" => Self::U32,
            "float" | "float32" => Self::F32,
            "double" | "float64" => Self::F64,
            _ => return None,
        })
    }

    /// Bytes of one value.
    pub fn size(self) -> usize {
        match self {
            Self::I8 | Self::U8 => 1,
            Self::I16 | Self::U16 => 2,
            Self::I32 | Self::U32 | Self::F32 => 4,
            Self::F64 => 8,
        }
    }

    /// The canonical header name.
    pub fn name(self) -> &'static str {
        match self {
            Self::I8 => "char",
            Self::U8 => "uchar",
            Self::I16 => "short",
            Self::U16 => "ushort",
            Self::I32 => "int",
            Self::U32 => "uint",
            Self::F32 => "float",
            Self::F64 => "double",
        }
    }

    /// The value at the start of `b` (at least [`size`](Self::size) bytes), as f64.
    pub fn read(self, b: &[u8], little_endian: bool) -> f64 {
        macro_rules! num {
            ($t:ty, $n:expr) => {{
                let mut a = [0u8; $n];
                a.copy_from_slice(&b[..$n]);
                (if little_endian { <$t>::from_le_bytes(a) } else { <$t>::from_be_bytes(a) }) as f64
            }};
        }
        match self {
            Self::I8 => b[0] as i8 as f64,
            Self::U8 => b[0] as f64,
            Self::I16 => num!(i16, 2),
            Self::U16 => num!(u16, 2),
            Self::I32 => num!(i32, 4),
            Self::U32 => num!(u32, 4),
            Self::F32 => num!(f32, 4),
            Self::F64 => num!(f64, 8),
        }
    }
}

/// One property of an element.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Property {
    pub name: String,
    /// `Some(count type)` for a list property.
    pub list: Option<Scalar>,
    /// The value type (of the list's items for a list).
    pub ty: Scalar,
    /// Header line that declared it (1-based).
    pub line: usize,
}

/// One element: name, record count, properties in file order.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Element {
    pub name: String,
    pub count: u64,
    pub props: Vec<Property>,
    /// Header line that declared it (1-based).
    pub line: usize,
}

/// A parsed header.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Header {
    pub format: Format,
    /// The format line's words after `format`, e.g. `binary_little_endian 1.0`.
    pub format_text: String,
    pub elements: Vec<Element>,
    /// Header lines, `end_header` included (the body's first ASCII line is `lines + 1`).
    pub lines: usize,
    /// Header bytes, `end_header\n` included (the body's offset).
    pub bytes: usize,
}

/// Why a header cannot be parsed.
#[derive(Debug, thiserror::Error)]
pub enum HeaderError {
    #[error("I/O error: {0}")]
    Io(#[from] io::Error),
    #[error("not a PLY file: expected first line `ply`, found {found:?}")]
    NotPly { found: String },
    #[error("PLY header line {line}: {msg}")]
    Line { line: usize, msg: String },
}

impl Header {
    /// The element called `name`, with its index.
    pub fn element(&self, name: &str) -> Option<(usize, &Element)> {
        self.elements.iter().enumerate().find(|(_, e)| e.name == name)
    }

    /// Reads the header from `r`, leaving `r` at the first body byte. At most `max_bytes`
    /// header bytes are read (a longer header is an error, not an allocation).
    pub fn read<R: BufRead>(r: &mut R, max_bytes: usize) -> Result<Header, HeaderError> {
        let mut total = 0usize;
        let mut raw = Vec::new();
        let mut next_line = |r: &mut R, line: usize| -> Result<Option<String>, HeaderError> {
            raw.clear();
            let n = r.by_ref().take((max_bytes - total.min(max_bytes)) as u64).read_until(b'\n', &mut raw)?;
            total += n;
            if n == 0 {
                return Ok(None);
            }
            if raw.last() != Some(&b'\n') {
                if total >= max_bytes {
                    return Err(HeaderError::Line {
                        line,
                        msg: format!("expected `end_header` within {max_bytes} bytes"),
                    });
                }
                return Ok(None);
            }
            raw.pop();
            if raw.last() == Some(&b'\r') {
                raw.pop();
            }
            Ok(Some(String::from_utf8_lossy(&raw).into_owned()))
        };
        let first = next_line(r, 1)?;
        if first.as_deref().map(str::trim_end) != Some("ply") {
            let found = first.unwrap_or_default();
            return Err(HeaderError::NotPly { found: found.chars().take(40).collect() });
        }
        let err = |line: usize, msg: String| HeaderError::Line { line, msg };
        let mut format: Option<(Format, String)> = None;
        let mut elements: Vec<Element> = Vec::new();
        let mut line = 1usize;
        loop {
            let Some(l) = next_line(r, line + 1)? else {
                return Err(err(line + 1, "expected `end_header`, found end of file".into()));
            };
            line += 1;
            let toks: Vec<&str> = l.split_whitespace().collect();
            match toks.first().copied() {
                None | Some("comment") | Some("obj_info") => {}
                Some("format") => {
                    let text = toks[1..].join(" ");
                    let f = match toks.get(1).copied() {
                        Some("ascii") => Format::Ascii,
                        Some("binary_little_endian") => Format::BinaryLe,
                        Some("binary_big_endian") => Format::BinaryBe,
                        _ => return Err(err(line, format!("unknown PLY format `{text}`"))),
                    };
                    format = Some((f, text));
                }
                Some("element") => {
                    if toks.len() != 3 {
                        return Err(err(line, format!("expected `element <name> <count>`, found `{l}`")));
                    }
                    let count: u64 = toks[2]
                        .parse()
                        .map_err(|_| err(line, format!("expected an element count, found `{}`", toks[2])))?;
                    elements.push(Element { name: toks[1].to_string(), count, props: Vec::new(), line });
                }
                Some("property") => {
                    let el = elements
                        .last_mut()
                        .ok_or_else(|| err(line, "expected `element` before `property`".into()))?;
                    let ty = |t: &str| {
                        Scalar::parse(t)
                            .ok_or_else(|| err(line, format!("expected a PLY scalar type, found `{t}`")))
                    };
                    let prop = if toks.get(1) == Some(&"list") {
                        if toks.len() != 5 {
                            return Err(err(
                                line,
                                format!("expected `property list <count type> <type> <name>`, found `{l}`"),
                            ));
                        }
                        Property {
                            name: toks[4].to_string(),
                            list: Some(ty(toks[2])?),
                            ty: ty(toks[3])?,
                            line,
                        }
                    } else {
                        if toks.len() != 3 {
                            return Err(err(line, format!("expected `property <type> <name>`, found `{l}`")));
                        }
                        Property { name: toks[2].to_string(), list: None, ty: ty(toks[1])?, line }
                    };
                    el.props.push(prop);
                }
                Some("end_header") => break,
                Some(other) => return Err(err(line, format!("expected a header keyword, found `{other}`"))),
            }
        }
        let Some((format, format_text)) = format else {
            return Err(err(line, "expected a `format` line, found none".into()));
        };
        Ok(Header { format, format_text, elements, lines: line, bytes: total })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_with_lists_and_crlf() {
        let text = b"ply\r\nformat ascii 1.0\r\ncomment x\r\nelement vertex 2\r\nproperty float x\r\n\
                     property list uchar int idx\r\nelement face 0\r\nend_header\r\nbody";
        let mut r = &text[..];
        let h = Header::read(&mut r, 1024).unwrap();
        assert_eq!(h.format, Format::Ascii);
        assert_eq!(h.lines, 8);
        assert_eq!(r, b"body");
        assert_eq!(h.bytes, text.len() - 4);
        let (i, v) = h.element("vertex").unwrap();
        assert_eq!((i, v.count, v.props.len()), (0, 2, 2));
        assert_eq!(v.props[1].list, Some(Scalar::U8));
        assert_eq!(v.props[1].ty, Scalar::I32);
    }

    #[test]
    fn header_errors_name_the_line() {
        let cases: [(&[u8], &str); 6] = [
            (b"solid\n", "not a PLY file"),
            (b"ply\nformat ascii 1.0\nelement vertex x\nend_header\n", "line 3: expected an element count"),
            (b"ply\nformat ascii 1.0\nproperty float x\nend_header\n", "line 3: expected `element` before"),
            (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty half x\nend_header\n", "found `half`"),
            (
                b"ply\nformat ascii 1.0\nelement vertex 1\n",
                "line 4: expected `end_header`, found end of file",
            ),
            (b"ply\nelement vertex 1\nend_header\n", "expected a `format` line"),
        ];
        for (bytes, want) in cases {
            let e = Header::read(&mut &bytes[..], 1024).unwrap_err().to_string();
            assert!(e.contains(want), "{e} lacks {want}");
        }
        let long = format!("ply\ncomment {}\n", "x".repeat(100));
        let e = Header::read(&mut long.as_bytes(), 64).unwrap_err().to_string();
        assert!(e.contains("within 64 bytes"), "{e}");
    }

    #[test]
    fn scalars_read_both_byte_orders() {
        assert_eq!(Scalar::I16.read(&(-2i16).to_le_bytes(), true), -2.0);
        assert_eq!(Scalar::U32.read(&7u32.to_be_bytes(), false), 7.0);
        assert_eq!(Scalar::F64.read(&1.5f64.to_le_bytes(), true), 1.5);
        assert_eq!(Scalar::parse("float32").map(Scalar::name), Some("float"));
    }
}
