//! Where object meshes come from.
//!
//! - `debian:chairs`: the chairs and stools of the Sweet Home 3D catalogs in
//!   `/usr/share/sweethome3d/furniture/*.sh3f` (package `sweethome3d-furniture`; Blend Swap
//!   CC0 and CC-BY 3.0 models, the only open set whose derived data may be redistributed).
//!   A catalog entry is a chair when its English name contains "chair" or "stool" and not
//!   "wheelchair" or "table". Each model is rotated by the catalog's `modelRotation` and
//!   scaled to its `width` x `height` x `depth`, as Sweet Home 3D shows it.
//! - `debian:airplanes`: `/usr/share/games/flightgear/AI/Aircraft/<type>/Models/*.ac`
//!   (package `flightgear-data-ai`, GPL-2+), the largest model of each aircraft type
//!   (liveries share geometry), shadows excluded.
//! - `debian:cars`: `/usr/share/games/torcs/cars/<car>/<car>.acc` (package `torcs-data`,
//!   GPL-2+), the full-detail model of each car (not the `-lod` ones).
//! - a directory: every `.ply`, `.obj`, `.ac`, `.acc` and `.off` file in it (not recursive),
//!   with the axis rule the user gives.
//!
//! GPL data is for local use and CI only: nothing rendered from it is committed.

use std::path::{Path, PathBuf};

use motionkit_base::{Error, Result};
use serde::{Deserialize, Serialize};

use super::nocs::AxisRule;
use crate::mesh::{self, MeshFormat, TriangleMesh};
use crate::zip::ZipArchive;

/// Object categories with a known source and axis rule.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Category {
    Chairs,
    Airplanes,
    Cars,
    /// A user's own meshes.
    Custom,
}

impl Category {
    pub fn name(self) -> &'static str {
        match self {
            Category::Chairs => "chairs",
            Category::Airplanes => "airplanes",
            Category::Cars => "cars",
            Category::Custom => "custom",
        }
    }

    /// The Debian package that provides the category.
    pub fn package(self) -> Option<&'static str> {
        match self {
            Category::Chairs => Some("sweethome3d-furniture"),
            Category::Airplanes => Some("flightgear-data-ai"),
            Category::Cars => Some("torcs-data"),
            Category::Custom => None,
        }
    }

    pub fn axes(self) -> Option<AxisRule> {
        match self {
            Category::Chairs => Some(AxisRule::SWEET_HOME_3D),
            Category::Airplanes => Some(AxisRule::FLIGHTGEAR),
            Category::Cars => Some(AxisRule::TORCS),
            Category::Custom => None,
        }
    }
}

/// Where to read meshes from (the `--meshes` argument).
#[derive(Clone, Debug, PartialEq)]
pub enum MeshSource {
    /// `debian:chairs|airplanes|cars`, optionally with another install root (for tests and
    /// unpacked `.deb` files).
    Debian {
        category: Category,
        root: PathBuf,
    },
    Directory {
        path: PathBuf,
        axes: AxisRule,
    },
}

impl MeshSource {
    /// Parse `debian:<category>` or a directory path (`axes` applies to a directory).
    pub fn parse(text: &str, axes: AxisRule) -> Result<MeshSource> {
        if let Some(name) = text.strip_prefix("debian:") {
            let category = match name {
                "chairs" => Category::Chairs,
                "airplanes" => Category::Airplanes,
                "cars" => Category::Cars,
                _ => {
                    return Err(Error::invalid(
                        "--meshes",
                        format!(
                            "unknown category '{name}' (expected debian:chairs, debian:airplanes or debian:cars)"
                        ),
                    ));
                }
            };
            return Ok(MeshSource::Debian { category, root: PathBuf::from("/") });
        }
        axes.validate().map_err(|m| Error::invalid("--up/--forward", m))?;
        Ok(MeshSource::Directory { path: PathBuf::from(text), axes })
    }

    pub fn category(&self) -> Category {
        match self {
            MeshSource::Debian { category, .. } => *category,
            MeshSource::Directory { .. } => Category::Custom,
        }
    }

    pub fn axes(&self) -> AxisRule {
        match self {
            MeshSource::Debian { category, .. } => category.axes().expect("debian category"),
            MeshSource::Directory { axes, .. } => *axes,
        }
    }

    /// List the objects, sorted by id, without reading their meshes.
    pub fn list(&self) -> Result<Vec<ObjectEntry>> {
        let mut out = match self {
            MeshSource::Debian { category: Category::Chairs, root } => sweet_home_chairs(root)?,
            MeshSource::Debian { category: Category::Airplanes, root } => flightgear(root)?,
            MeshSource::Debian { category: Category::Cars, root } => torcs(root)?,
            MeshSource::Debian { category: Category::Custom, .. } => unreachable!(),
            MeshSource::Directory { path, .. } => directory(path)?,
        };
        out.sort_by(|a, b| a.id.cmp(&b.id));
        out.dedup_by(|a, b| a.id == b.id);
        Ok(out)
    }
}

/// One object of a source: enough to load it.
#[derive(Clone, Debug, PartialEq)]
pub struct ObjectEntry {
    /// Stable id (file-name safe), unique within the source.
    pub id: String,
    /// Human name (catalog name or file stem).
    pub name: String,
    pub license: String,
    location: Location,
}

#[derive(Clone, Debug, PartialEq)]
enum Location {
    File(PathBuf),
    Catalog { archive: PathBuf, member: String, rotation: Option<[[f64; 3]; 3]>, size: [f64; 3] },
}

/// A loaded object: its mesh in the source frame (catalog rotation and size applied).
#[derive(Clone, Debug)]
pub struct SourceObject {
    pub id: String,
    pub name: String,
    pub license: String,
    pub mesh: TriangleMesh,
    /// Degenerate triangles dropped on load.
    pub dropped_triangles: usize,
}

impl ObjectEntry {
    /// Read and clean the mesh (a mesh with no usable triangle is an error).
    pub fn load(&self) -> Result<SourceObject> {
        let (mut mesh, at) = match &self.location {
            Location::File(path) => (mesh::read_mesh(path)?, path.display().to_string()),
            Location::Catalog { archive, member, rotation, size } => {
                let at = format!("{}:{member}", archive.display());
                let bytes = ZipArchive::open(archive)?.read(member)?;
                let mut m = mesh::read_obj_text(&String::from_utf8_lossy(&bytes), &at)?;
                place_catalog_model(&mut m, rotation.as_ref(), *size);
                (m, at)
            }
        };
        let report = mesh.clean(&at)?;
        Ok(SourceObject {
            id: self.id.clone(),
            name: self.name.clone(),
            license: self.license.clone(),
            mesh,
            dropped_triangles: report.degenerate_triangles,
        })
    }
}

/// Rotate by the catalog's `modelRotation` (row-major, `R v`), then scale each axis so the
/// bounding box is `size` = (width, height, depth).
fn place_catalog_model(mesh: &mut TriangleMesh, rotation: Option<&[[f64; 3]; 3]>, size: [f64; 3]) {
    if let Some(r) = rotation {
        for v in &mut mesh.vertices {
            let p = v.map(f64::from);
            *v = std::array::from_fn(|i| (0..3).map(|j| r[i][j] * p[j]).sum::<f64>() as f32);
        }
    }
    let (lo, hi) = mesh.bounds();
    for v in &mut mesh.vertices {
        for k in 0..3 {
            let extent = hi[k] - lo[k];
            if extent > 0.0 && size[k] > 0.0 {
                v[k] = ((v[k] as f64 - lo[k]) * size[k] / extent) as f32;
            }
        }
    }
}

fn safe_id(s: &str) -> String {
    s.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' { c } else { '_' }).collect()
}

/// Java `.properties` values (`\uXXXX` escapes decoded; the rest Latin-1).
fn properties(bytes: &[u8]) -> Vec<(String, String)> {
    let text: String = bytes.iter().map(|&b| b as char).collect();
    let mut out = Vec::new();
    for line in text.lines() {
        let line = line.trim_start();
        if line.starts_with('#') || line.starts_with('!') {
            continue;
        }
        let Some((k, v)) = line.split_once('=') else { continue };
        let mut value = String::new();
        let mut chars = v.trim().chars().peekable();
        while let Some(c) = chars.next() {
            if c != '\\' {
                value.push(c);
                continue;
            }
            match chars.next() {
                Some('u') => {
                    let hex: String = chars.by_ref().take(4).collect();
                    if let Some(ch) = u32::from_str_radix(&hex, 16).ok().and_then(char::from_u32) {
                        value.push(ch);
                    }
                }
                Some(other) => value.push(other),
                None => {}
            }
        }
        out.push((k.trim().to_string(), value));
    }
    out
}

fn is_chair(name: &str) -> bool {
    let n = name.to_ascii_lowercase();
    (n.contains("chair") || n.contains("stool"))
        && !n.contains("wheelchair")
        && !n.contains("table")
}

fn sweet_home_chairs(root: &Path) -> Result<Vec<ObjectEntry>> {
    let dir = root.join("usr/share/sweethome3d/furniture");
    let catalogs = sorted_files(&dir, |p| p.extension().is_some_and(|e| e == "sh3f"))
        .map_err(|_| missing(Category::Chairs, &dir))?;
    if catalogs.is_empty() {
        return Err(missing(Category::Chairs, &dir));
    }
    let mut out = Vec::new();
    for archive in catalogs {
        let zip = ZipArchive::open(&archive)?;
        let props = properties(&zip.read("PluginFurnitureCatalog.properties")?);
        let get = |key: &str| props.iter().find(|(k, _)| k == key).map(|(_, v)| v.as_str());
        let license = get("license").unwrap_or("see the catalog").to_string();
        let stem = archive.file_stem().and_then(|s| s.to_str()).unwrap_or("catalog").to_string();
        for (key, name) in &props {
            let Some(n) = key.strip_prefix("name#") else { continue };
            if !is_chair(name) {
                continue;
            }
            let Some(model) = get(&format!("model#{n}")) else { continue };
            let number =
                |field: &str| get(&format!("{field}#{n}")).and_then(|v| v.parse::<f64>().ok());
            let size = [
                number("width").unwrap_or(0.0),
                number("height").unwrap_or(0.0),
                number("depth").unwrap_or(0.0),
            ];
            let rotation = get(&format!("modelRotation#{n}")).and_then(|v| {
                let m: Vec<f64> = v.split_whitespace().filter_map(|w| w.parse().ok()).collect();
                (m.len() == 9)
                    .then(|| std::array::from_fn(|i| std::array::from_fn(|j| m[i * 3 + j])))
            });
            let member = model.trim_start_matches('/').to_string();
            let creator = get(&format!("creator#{n}")).unwrap_or("unknown");
            let model_stem =
                Path::new(&member).file_stem().and_then(|s| s.to_str()).unwrap_or("model");
            out.push(ObjectEntry {
                id: safe_id(&format!("{stem}-{model_stem}")),
                name: name.clone(),
                license: format!("{license}; model by {creator} (Sweet Home 3D catalog {stem})"),
                location: Location::Catalog { archive: archive.clone(), member, rotation, size },
            });
        }
    }
    Ok(out)
}

fn flightgear(root: &Path) -> Result<Vec<ObjectEntry>> {
    let dir = root.join("usr/share/games/flightgear/AI/Aircraft");
    let types =
        sorted_files(&dir, |p| p.is_dir()).map_err(|_| missing(Category::Airplanes, &dir))?;
    let mut out = Vec::new();
    for t in types {
        let models = sorted_files(&t.join("Models"), |p| {
            p.extension().is_some_and(|e| e == "ac")
                && !p.to_string_lossy().to_ascii_lowercase().contains("shadow")
        })
        .unwrap_or_default();
        let Some(largest) =
            models.into_iter().max_by_key(|p| std::fs::metadata(p).map_or(0, |m| m.len()))
        else {
            continue;
        };
        let name = t.file_name().and_then(|s| s.to_str()).unwrap_or("aircraft").to_string();
        out.push(ObjectEntry {
            id: safe_id(&format!("fg-{name}")),
            name,
            license: "GPL-2+ (FlightGear)".into(),
            location: Location::File(largest),
        });
    }
    if out.is_empty() {
        return Err(missing(Category::Airplanes, &dir));
    }
    Ok(out)
}

fn torcs(root: &Path) -> Result<Vec<ObjectEntry>> {
    let dir = root.join("usr/share/games/torcs/cars");
    let cars = sorted_files(&dir, |p| p.is_dir()).map_err(|_| missing(Category::Cars, &dir))?;
    let mut out = Vec::new();
    for car in cars {
        let name = car.file_name().and_then(|s| s.to_str()).unwrap_or("car").to_string();
        let file = car.join(format!("{name}.acc"));
        if file.is_file() {
            out.push(ObjectEntry {
                id: safe_id(&format!("torcs-{name}")),
                name,
                license: "GPL-2+ (TORCS)".into(),
                location: Location::File(file),
            });
        }
    }
    if out.is_empty() {
        return Err(missing(Category::Cars, &dir));
    }
    Ok(out)
}

fn directory(path: &Path) -> Result<Vec<ObjectEntry>> {
    let files = sorted_files(path, |p| MeshFormat::of(p).is_some())
        .map_err(|e| Error::io(path, "list", e))?;
    if files.is_empty() {
        return Err(Error::invalid(
            path.display(),
            "no mesh files (.ply, .obj, .ac, .acc, .off) in the directory",
        ));
    }
    Ok(files
        .into_iter()
        .map(|f| {
            let name = f.file_stem().and_then(|s| s.to_str()).unwrap_or("mesh").to_string();
            ObjectEntry {
                id: safe_id(&name),
                name,
                license: "user data".into(),
                location: Location::File(f),
            }
        })
        .collect())
}

fn sorted_files(dir: &Path, keep: impl Fn(&Path) -> bool) -> std::io::Result<Vec<PathBuf>> {
    let mut out: Vec<PathBuf> = std::fs::read_dir(dir)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| keep(p))
        .collect();
    out.sort();
    Ok(out)
}

fn missing(category: Category, dir: &Path) -> Error {
    Error::invalid(
        dir.display(),
        format!(
            "no {} here: install the Debian package (apt-get install {})",
            category.name(),
            category.package().unwrap_or("?")
        ),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chair_names_and_java_properties() {
        assert!(is_chair("Oak chair") && is_chair("Bar stool") && is_chair("Armchair"));
        assert!(!is_chair("Wheelchair") && !is_chair("Table with chairs") && !is_chair("Sofa"));
        let p = properties(b"# c\nname#1=Caf\\u00e9 chair\nwidth#1 = 49.5\n");
        assert_eq!(p[0], ("name#1".to_string(), "Caf\u{e9} chair".to_string()));
        assert_eq!(p[1].1, "49.5");
    }

    #[test]
    fn a_directory_without_meshes_and_a_missing_package_are_explained() {
        let dir = motionkit_base::fs::ScratchPath::new("motionkit-objects");
        std::fs::create_dir_all(&dir).unwrap();
        let axes = AxisRule::SWEET_HOME_3D;
        let err = MeshSource::parse(dir.to_str().unwrap(), axes).unwrap().list().unwrap_err();
        assert!(err.to_string().contains("no mesh files"), "{err}");
        let source = MeshSource::Debian { category: Category::Cars, root: dir.to_path_buf() };
        assert!(source.list().unwrap_err().to_string().contains("apt-get install torcs-data"));
        assert!(MeshSource::parse("debian:boats", axes).unwrap_err().to_string().contains("boats"));
    }
}
