//! PLY and OBJ file I/O.
//!
//! **PLY written** by [`Mesh::write_ply`]: `binary_little_endian 1.0`, header lines separated by
//! `\n`, exactly
//! `ply / format binary_little_endian 1.0 / comment nfslam-mesh / element vertex N /
//! property double x|y|z [/ property double nx|ny|nz] / element face M /
//! property list uchar uint vertex_indices / end_header`, then per vertex 3 (or 6) f64 and per
//! face a `3u8` and three u32. The same mesh always gives the same bytes.
//!
//! **PLY read** by [`Mesh::read_ply`]: ASCII and binary little/big endian; vertex properties of
//! any scalar type (`x y z` required, `nx ny nz` used when all three are present, others
//! skipped); faces as a list property named `vertex_indices` or `vertex_index`, polygons fan
//! triangulated; other elements skipped.
//!
//! **OBJ written** by [`Mesh::write_obj`]: `v x y z`, then `vn` lines when normals exist, then
//! `f a//a b//b c//c` (or `f a b c`), 1-based, numbers in Rust's shortest round-trip form.
//!
//! **OBJ read** by [`Mesh::read_obj`]: `v` and `f` (forms `a`, `a/t`, `a//n`, `a/t/n`,
//! negative indices), polygons fan triangulated; other statements ignored. Normals are kept
//! only when every face corner uses the normal index equal to its vertex index (as written
//! here); otherwise the mesh is returned without normals.

use crate::{Mesh, MeshError};
use std::io::{BufRead, Read, Write};
use std::path::Path;

fn io_err(path: &Path, source: std::io::Error) -> MeshError {
    MeshError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn fmt_err(path: &Path, what: impl Into<String>) -> MeshError {
    MeshError::Format {
        path: path.to_path_buf(),
        what: what.into(),
    }
}

impl Mesh {
    /// Writes binary little-endian PLY (format in the [`io`](crate::io) module docs).
    pub fn write_ply(&self, path: &Path) -> Result<(), MeshError> {
        self.validate().map_err(|what| MeshError::Invalid {
            path: path.to_path_buf(),
            what,
        })?;
        let mut buf =
            Vec::with_capacity(200 + self.vertices.len() * 48 + self.triangles.len() * 13);
        buf.extend_from_slice(b"ply\nformat binary_little_endian 1.0\ncomment nfslam-mesh\n");
        buf.extend_from_slice(format!("element vertex {}\n", self.vertices.len()).as_bytes());
        buf.extend_from_slice(b"property double x\nproperty double y\nproperty double z\n");
        let with_normals = !self.normals.is_empty();
        if with_normals {
            buf.extend_from_slice(b"property double nx\nproperty double ny\nproperty double nz\n");
        }
        buf.extend_from_slice(format!("element face {}\n", self.triangles.len()).as_bytes());
        buf.extend_from_slice(b"property list uchar uint vertex_indices\nend_header\n");
        for (i, v) in self.vertices.iter().enumerate() {
            for c in v {
                buf.extend_from_slice(&c.to_le_bytes());
            }
            if with_normals {
                for c in &self.normals[i] {
                    buf.extend_from_slice(&c.to_le_bytes());
                }
            }
        }
        for t in &self.triangles {
            buf.push(3);
            for k in t {
                buf.extend_from_slice(&k.to_le_bytes());
            }
        }
        std::fs::write(path, buf).map_err(|e| io_err(path, e))
    }

    /// Writes Wavefront OBJ (format in the [`io`](crate::io) module docs).
    pub fn write_obj(&self, path: &Path) -> Result<(), MeshError> {
        self.validate().map_err(|what| MeshError::Invalid {
            path: path.to_path_buf(),
            what,
        })?;
        let f = std::fs::File::create(path).map_err(|e| io_err(path, e))?;
        let mut w = std::io::BufWriter::new(f);
        let res = (|| -> std::io::Result<()> {
            writeln!(w, "# nfslam-mesh")?;
            for v in &self.vertices {
                writeln!(w, "v {} {} {}", v[0], v[1], v[2])?;
            }
            for n in &self.normals {
                writeln!(w, "vn {} {} {}", n[0], n[1], n[2])?;
            }
            let with_normals = !self.normals.is_empty();
            for t in &self.triangles {
                let (a, b, c) = (t[0] + 1, t[1] + 1, t[2] + 1);
                if with_normals {
                    writeln!(w, "f {a}//{a} {b}//{b} {c}//{c}")?;
                } else {
                    writeln!(w, "f {a} {b} {c}")?;
                }
            }
            w.flush()
        })();
        res.map_err(|e| io_err(path, e))
    }

    /// Reads a PLY file (ASCII or binary; see the [`io`](crate::io) module docs).
    pub fn read_ply(path: &Path) -> Result<Mesh, MeshError> {
        let bytes = std::fs::read(path).map_err(|e| io_err(path, e))?;
        read_ply_bytes(&bytes).map_err(|what| fmt_err(path, what))
    }

    /// Reads an OBJ file (see the [`io`](crate::io) module docs).
    pub fn read_obj(path: &Path) -> Result<Mesh, MeshError> {
        let f = std::fs::File::open(path).map_err(|e| io_err(path, e))?;
        read_obj_reader(std::io::BufReader::new(f), path)
    }

    /// Reads a `.ply` or `.obj` file, chosen by the extension (case-insensitive).
    pub fn read(path: &Path) -> Result<Mesh, MeshError> {
        match path
            .extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase())
            .as_deref()
        {
            Some("ply") => Mesh::read_ply(path),
            Some("obj") => Mesh::read_obj(path),
            _ => Err(fmt_err(
                path,
                "unknown mesh extension (expected .ply or .obj)",
            )),
        }
    }
}

fn read_obj_reader(r: impl BufRead, path: &Path) -> Result<Mesh, MeshError> {
    let mut mesh = Mesh::default();
    let mut normals = Vec::new();
    let mut normals_match = true;
    for (lineno, line) in r.lines().enumerate() {
        let line = line.map_err(|e| io_err(path, e))?;
        let mut it = line.split_whitespace();
        let tag = it.next();
        let ln = lineno + 1;
        match tag {
            Some("v") | Some("vn") => {
                let mut c = [0.0f64; 3];
                for slot in c.iter_mut() {
                    let tok = it.next().ok_or_else(|| {
                        fmt_err(path, format!("line {ln}: expected 3 coordinates"))
                    })?;
                    *slot = tok
                        .parse()
                        .map_err(|_| fmt_err(path, format!("line {ln}: bad number {tok:?}")))?;
                    if !slot.is_finite() {
                        return Err(fmt_err(path, format!("line {ln}: non-finite coordinate")));
                    }
                }
                if tag == Some("v") {
                    mesh.vertices.push(c);
                } else {
                    normals.push(c);
                }
            }
            Some("f") => {
                let mut idx: Vec<u32> = Vec::new();
                for tok in it {
                    let mut parts = tok.split('/');
                    let resolve = |s: &str, n: usize| -> Result<u32, MeshError> {
                        let i: i64 = s
                            .parse()
                            .map_err(|_| fmt_err(path, format!("line {ln}: bad index {tok:?}")))?;
                        let r = if i < 0 { n as i64 + i } else { i - 1 };
                        if r < 0 || r >= n as i64 {
                            return Err(fmt_err(
                                path,
                                format!("line {ln}: index {i} out of range ({n} defined)"),
                            ));
                        }
                        Ok(r as u32)
                    };
                    let vi = resolve(parts.next().unwrap_or(""), mesh.vertices.len())?;
                    let _tex = parts.next();
                    match parts.next() {
                        Some(s) if !s.is_empty() => {
                            let ni = resolve(s, normals.len())?;
                            if ni != vi {
                                normals_match = false;
                            }
                        }
                        _ => normals_match = false,
                    }
                    idx.push(vi);
                }
                if idx.len() < 3 {
                    return Err(fmt_err(
                        path,
                        format!("line {ln}: face with fewer than 3 vertices"),
                    ));
                }
                for k in 1..idx.len() - 1 {
                    mesh.triangles.push([idx[0], idx[k], idx[k + 1]]);
                }
            }
            _ => {}
        }
    }
    if normals_match && normals.len() == mesh.vertices.len() && !mesh.triangles.is_empty() {
        mesh.normals = normals;
    }
    Ok(mesh)
}

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Scalar {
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
    fn parse(s: &str) -> Option<Scalar> {
        Some(match s {
            "char" | "int8" => Scalar::I8,
            "uchar" | "uint8" => Scalar::U8,
            "short" | "int16" => Scalar::I16,
            "ushort" | "uint16" => Scalar::U16,
            "int" | "int32" => Scalar::I32,
            "uint" | "uint32" => Scalar::U32,
            "float" | "float32" => Scalar::F32,
            "double" | "float64" => Scalar::F64,
            _ => return None,
        })
    }
    fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }
}

enum Prop {
    Scalar(String, Scalar),
    List(String, Scalar, Scalar),
}

struct Element {
    name: String,
    count: usize,
    props: Vec<Prop>,
}

#[derive(Clone, Copy, PartialEq)]
enum Format {
    Ascii,
    Le,
    Be,
}

struct Cursor<'a> {
    data: &'a [u8],
    pos: usize,
    fmt: Format,
}

impl Cursor<'_> {
    fn take(&mut self, n: usize) -> Result<&[u8], String> {
        if self.pos + n > self.data.len() {
            return Err(format!("truncated binary data at byte {}", self.pos));
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    fn read(&mut self, t: Scalar) -> Result<f64, String> {
        let mut b = [0u8; 8];
        let n = t.size();
        b[..n].copy_from_slice(self.take(n)?);
        if self.fmt == Format::Be {
            b[..n].reverse();
        }
        Ok(match t {
            Scalar::I8 => b[0] as i8 as f64,
            Scalar::U8 => b[0] as f64,
            Scalar::I16 => i16::from_le_bytes([b[0], b[1]]) as f64,
            Scalar::U16 => u16::from_le_bytes([b[0], b[1]]) as f64,
            Scalar::I32 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Scalar::U32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Scalar::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Scalar::F64 => f64::from_le_bytes(b),
        })
    }
}

fn read_ply_bytes(bytes: &[u8]) -> Result<Mesh, String> {
    // Header.
    let end = b"end_header";
    let hpos = bytes
        .windows(end.len())
        .position(|w| w == end)
        .ok_or("no end_header (not a PLY file?)")?;
    let mut body = hpos + end.len();
    while body < bytes.len() && bytes[body] != b'\n' {
        body += 1;
    }
    body += 1;
    let header = std::str::from_utf8(&bytes[..hpos]).map_err(|_| "header is not UTF-8")?;
    let mut lines = header.lines();
    if lines.next().map(str::trim) != Some("ply") {
        return Err("missing 'ply' magic".into());
    }
    let mut fmt = None;
    let mut elements: Vec<Element> = Vec::new();
    for line in lines {
        let tok: Vec<&str> = line.split_whitespace().collect();
        match tok.first().copied() {
            Some("format") => {
                fmt = Some(match tok.get(1).copied() {
                    Some("ascii") => Format::Ascii,
                    Some("binary_little_endian") => Format::Le,
                    Some("binary_big_endian") => Format::Be,
                    other => return Err(format!("unknown format {other:?}")),
                })
            }
            Some("element") => {
                let name = tok.get(1).ok_or("element without name")?.to_string();
                let count = tok
                    .get(2)
                    .and_then(|c| c.parse().ok())
                    .ok_or_else(|| format!("element {name}: bad count"))?;
                elements.push(Element {
                    name,
                    count,
                    props: Vec::new(),
                });
            }
            Some("property") => {
                let el = elements.last_mut().ok_or("property before any element")?;
                if tok.get(1) == Some(&"list") {
                    if tok.len() < 5 {
                        return Err(format!("bad list property line {line:?}"));
                    }
                    let ct = Scalar::parse(tok[2]).ok_or_else(|| format!("bad type {}", tok[2]))?;
                    let it = Scalar::parse(tok[3]).ok_or_else(|| format!("bad type {}", tok[3]))?;
                    el.props.push(Prop::List(tok[4].to_string(), ct, it));
                } else {
                    if tok.len() < 3 {
                        return Err(format!("bad property line {line:?}"));
                    }
                    let t = Scalar::parse(tok[1]).ok_or_else(|| format!("bad type {}", tok[1]))?;
                    el.props.push(Prop::Scalar(tok[2].to_string(), t));
                }
            }
            _ => {}
        }
    }
    let fmt = fmt.ok_or("no format line")?;
    let mut mesh = Mesh::default();
    let mut normals = Vec::new();
    let data = &bytes[body.min(bytes.len())..];
    let mut cur = Cursor { data, pos: 0, fmt };
    let text = if fmt == Format::Ascii {
        Some(std::str::from_utf8(data).map_err(|_| "ASCII body is not UTF-8")?)
    } else {
        None
    };
    let mut words = text.map(|t| t.split_whitespace());
    let mut next = |cur: &mut Cursor, t: Scalar| -> Result<f64, String> {
        match words.as_mut() {
            Some(w) => {
                let s = w.next().ok_or("ASCII body ends early")?;
                s.parse::<f64>()
                    .map_err(|_| format!("bad ASCII number {s:?}"))
            }
            None => cur.read(t),
        }
    };
    for el in &elements {
        // Every item of an element reads at least one byte of the body (a token in ASCII), so
        // a count beyond the body's length cannot be true; an element without properties
        // would loop over its count reading nothing (cargo-fuzz: a 269-byte header claiming
        // 8.2e18 items of an element with none hung the reader).
        if el.count > 0 && el.props.is_empty() {
            return Err(format!(
                "element {}: {} items but no properties",
                el.name, el.count
            ));
        }
        if el.count > data.len() {
            return Err(format!(
                "element {}: {} items, but the body has only {} bytes",
                el.name,
                el.count,
                data.len()
            ));
        }
        let pos = |n: &str| {
            el.props
                .iter()
                .position(|p| matches!(p, Prop::Scalar(m, _) if m == n))
        };
        let (ix, iy, iz) = (pos("x"), pos("y"), pos("z"));
        let (inx, iny, inz) = (pos("nx"), pos("ny"), pos("nz"));
        let has_normals = inx.is_some() && iny.is_some() && inz.is_some();
        let mut vals = vec![0.0; el.props.len()];
        for i in 0..el.count {
            let mut face: Vec<u32> = Vec::new();
            for (k, p) in el.props.iter().enumerate() {
                match p {
                    Prop::Scalar(_, t) => vals[k] = next(&mut cur, *t)?,
                    Prop::List(name, ct, it) => {
                        let n = next(&mut cur, *ct)?;
                        if !(0.0..=1e6).contains(&n) {
                            return Err(format!("{} {i}: bad list length {n}", el.name));
                        }
                        let is_face = el.name == "face"
                            && (name == "vertex_indices" || name == "vertex_index");
                        for _ in 0..n as usize {
                            let v = next(&mut cur, *it)?;
                            if is_face {
                                face.push(v as u32);
                            }
                        }
                    }
                }
            }
            if el.name == "vertex" {
                let (Some(x), Some(y), Some(z)) = (ix, iy, iz) else {
                    return Err("vertex element lacks x, y or z".into());
                };
                let v = [vals[x], vals[y], vals[z]];
                if v.iter().any(|c| !c.is_finite()) {
                    return Err(format!("vertex {i} is not finite"));
                }
                mesh.vertices.push(v);
                if has_normals {
                    normals.push([
                        vals[inx.unwrap_or(0)],
                        vals[iny.unwrap_or(0)],
                        vals[inz.unwrap_or(0)],
                    ]);
                }
            } else if el.name == "face" {
                if face.len() < 3 {
                    return Err(format!("face {i} has fewer than 3 vertices"));
                }
                for k in 1..face.len() - 1 {
                    mesh.triangles.push([face[0], face[k], face[k + 1]]);
                }
            }
        }
    }
    mesh.normals = normals;
    mesh.validate()?;
    Ok(mesh)
}

/// Reads all of `r` (helper for tests and callers holding bytes).
pub fn read_ply_from(mut r: impl Read) -> Result<Mesh, String> {
    let mut b = Vec::new();
    r.read_to_end(&mut b).map_err(|e| e.to_string())?;
    read_ply_bytes(&b)
}
