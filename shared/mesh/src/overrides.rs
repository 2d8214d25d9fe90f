//! The orientation overrides file: manual corrections for the meshes the automatic rules of
//! [`crate::orient`] get wrong.
//!
//! Plain text, one mesh per line, fields separated by commas:
//!
//! ```text
//! # name, vertices, faces, forward, up, length_m, note
//! car_0236, 16547, 10580, , +z, , lies on its side in the file
//! ```
//!
//! `name` is the file name without extension; `vertices` and `faces` are the counts of the file
//! as read (a line applies only to a mesh with exactly these counts, so an entry never
//! silently applies to another user's mesh of the same name; `*` matches any count).
//! `forward` and `up` are signed input axes (`+x`, `-y`, ...), `length_m` the length in
//! metres; an empty field leaves that decision to the rules. `forward` = `skip` excludes the
//! mesh (e.g. half a car, doors open), with the note as the reason. Everything after the
//! sixth comma is a free-text note. Blank lines and lines starting with `#` are ignored.

use crate::orient::{OrientOverride, SignedAxis};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

const SHIPPED: &str = include_str!("../car-mesh-overrides.csv");

/// One line of the overrides file.
#[derive(Clone, Debug, PartialEq)]
pub struct OverrideEntry {
    /// Vertex count the entry applies to (`None`: any).
    pub vertices: Option<usize>,
    /// Face count the entry applies to (`None`: any).
    pub faces: Option<usize>,
    /// The corrections.
    pub correction: OrientOverride,
    /// Exclude the mesh (`forward` = `skip`).
    pub skip: bool,
    /// Why (free text).
    pub note: String,
}

/// All entries of an overrides file, by mesh name.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Overrides {
    /// The file they came from (empty when built in code).
    pub path: PathBuf,
    /// Entries by name.
    pub entries: BTreeMap<String, OverrideEntry>,
}

impl Overrides {
    /// Parses overrides text; errors name the line and field.
    pub fn parse(text: &str, path: &Path) -> Result<Overrides, String> {
        let mut entries = BTreeMap::new();
        for (i, line) in text.lines().enumerate() {
            let l = line.trim();
            if l.is_empty() || l.starts_with('#') {
                continue;
            }
            let at = |what: String| format!("{}:{}: {what}", path.display(), i + 1);
            let f: Vec<&str> = l.splitn(7, ',').map(str::trim).collect();
            if f.len() < 6 {
                return Err(at(format!(
                    "expected at least 6 comma-separated fields (name, vertices, faces, forward, up, length_m), got {}",
                    f.len()
                )));
            }
            let count = |s: &str, what: &str| -> Result<Option<usize>, String> {
                if s == "*" {
                    Ok(None)
                } else {
                    s.parse()
                        .map(Some)
                        .map_err(|_| at(format!("{what} `{s}` is not a count or `*`")))
                }
            };
            let axis = |s: &str| -> Result<Option<SignedAxis>, String> {
                if s.is_empty() {
                    Ok(None)
                } else {
                    SignedAxis::parse(s).map(Some).map_err(at)
                }
            };
            let length_m = if f[5].is_empty() {
                None
            } else {
                match f[5].parse::<f64>() {
                    Ok(v) if v.is_finite() && v > 0.0 => Some(v),
                    _ => return Err(at(format!("length_m `{}` is not a positive number", f[5]))),
                }
            };
            let skip = f[3].eq_ignore_ascii_case("skip");
            let e = OverrideEntry {
                vertices: count(f[1], "vertices")?,
                faces: count(f[2], "faces")?,
                skip,
                correction: OrientOverride {
                    forward: if skip { None } else { axis(f[3])? },
                    up: axis(f[4])?,
                    length_m,
                },
                note: f.get(6).unwrap_or(&"").to_string(),
            };
            if let (Some(a), Some(b)) = (e.correction.forward, e.correction.up)
                && a.axis == b.axis
            {
                return Err(at(format!("forward {a} and up {b} are the same axis")));
            }
            if entries.insert(f[0].to_string(), e).is_some() {
                return Err(at(format!("second entry for `{}`", f[0])));
            }
        }
        Ok(Overrides {
            path: path.to_path_buf(),
            entries,
        })
    }

    /// Reads and parses an overrides file.
    pub fn read(path: &Path) -> Result<Overrides, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        Overrides::parse(&text, path)
    }

    /// The overrides shipped with this crate (`car-mesh-overrides.csv`: the meshes of
    /// `../shared/realdata/car-meshes` the rules get wrong), compiled in.
    pub fn shipped() -> Overrides {
        Overrides::parse(SHIPPED, Path::new("shared/mesh/car-mesh-overrides.csv"))
            .expect("the shipped overrides file parses (tested)")
    }

    /// Entries of `self` and of `other`; `other`'s win for the same name.
    pub fn merged(mut self, other: Overrides) -> Overrides {
        self.entries.extend(other.entries);
        if !other.path.as_os_str().is_empty() {
            self.path = other.path;
        }
        self
    }

    /// The entry for a mesh named `name` with these counts, if one applies.
    pub fn lookup(&self, name: &str, vertices: usize, faces: usize) -> Option<&OverrideEntry> {
        self.entries.get(name).filter(|e| {
            e.vertices.is_none_or(|v| v == vertices) && e.faces.is_none_or(|f| f == faces)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_matches_counts() {
        let t = "# comment\n\ncar_1, 10, 20, -y, +z, 4.5, a note, with a comma\ncar_2, *, *, , , 3.9,\ncar_4, 1, 2, skip, , , half a car\n";
        let o = Overrides::parse(t, Path::new("o.csv")).unwrap();
        let e = o.lookup("car_1", 10, 20).unwrap();
        assert_eq!(e.correction.forward, Some(SignedAxis::parse("-y").unwrap()));
        assert_eq!(e.correction.up, Some(SignedAxis::parse("z").unwrap()));
        assert_eq!(e.correction.length_m, Some(4.5));
        assert_eq!(e.note, "a note, with a comma");
        assert!(o.lookup("car_1", 10, 21).is_none());
        assert!(o.lookup("car_2", 1, 2).unwrap().correction.up.is_none());
        assert!(o.lookup("car_3", 1, 2).is_none());
        let e = o.lookup("car_4", 1, 2).unwrap();
        assert!(e.skip && !o.lookup("car_1", 10, 20).unwrap().skip);
        assert_eq!(e.note, "half a car");
    }

    #[test]
    fn shipped_file_parses() {
        assert!(!Overrides::shipped().entries.is_empty());
    }

    #[test]
    fn errors_name_line_and_field() {
        for (t, want) in [
            ("a, 1, 2, +q, , ,", "o.csv:1: `+q` is not a signed axis"),
            ("\na, x, 2, , , ,", "o.csv:2: vertices `x`"),
            ("a, 1, 2, , , -3,", "length_m `-3`"),
            ("a, 1, 2, +z, -z, ,", "same axis"),
            ("a, 1, 2", "at least 6"),
            ("a,*,*,,,,\na,*,*,,,,", "o.csv:2: second entry"),
        ] {
            let e = Overrides::parse(t, Path::new("o.csv")).unwrap_err();
            assert!(e.contains(want), "{e} should contain {want}");
        }
    }
}
