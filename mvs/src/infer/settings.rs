//! What `lamvs infer` runs with: the network settings of a preset (SPEC
//! §8.3), per-scene settings (views `N'`, size limits, the confidence
//! thresholds fusion applies; SPEC §9.6), the shard of the reference views a
//! machine takes, and the run-wide options.
//!
//! Precedence, lowest first: the preset (for `tanks` including the built-in
//! §9.6 table keyed by scene folder name), then explicit command-line flags
//! (for every scene), then the entry of the scene in a `--scene-settings`
//! file (the most specific). Each scene is resolved on its own, so one
//! scene's overrides never leak into the next (the reference's bug, SPEC §15).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::error::{MvsError, Result};
use crate::io::read_text;
use crate::model::LamvsConfig;

/// The two published test settings (SPEC §8.3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Preset {
    /// DTU: `N' = 5`, `N_t = 5`, `D = (48, 32, 8)`, ratios `(4, 1, 0.5)`,
    /// at most 864 × 1152.
    Dtu,
    /// Tanks and Temples: `N' = 11`, `N_t = 9`, `D = (96, 64, 16)`, ratios
    /// `(2, 0.5, 0.25)`, `L = 192`, scale 1.06, size limits and confidence
    /// thresholds per scene from the §9.6 table (864 × 1152 and the default
    /// thresholds for scenes not in it).
    Tanks,
}

/// The default photometric thresholds of the filters, `(τ1, τ2, τ3)` for
/// stage 1, stage 2 and the final confidence (SPEC §9.2, `--conf 0.1 0.15 0.5`).
pub const DEFAULT_CONF: [f32; 3] = [0.1, 0.15, 0.5];

/// Largest accepted `N'` and image side: bounds on values read from files
/// and flags before anything is allocated from them.
pub const MAX_VIEWS: usize = 256;
pub const MAX_SIDE: usize = 16384;

/// SPEC §9.6: `(scene, max_h, max_w, τ1, τ2, τ3)`.
const TANKS_TABLE: [(&str, usize, usize, [f32; 3]); 14] = [
    ("Family", 1080, 2048, [0.0, 0.6, 0.0]),
    ("Francis", 1080, 2048, [0.0, 0.7, 0.0]),
    ("Horse", 1080, 2048, [0.0, 0.2, 0.0]),
    ("Lighthouse", 1080, 2048, [0.0, 0.7, 0.0]),
    ("M60", 1080, 2048, [0.0, 0.7, 0.0]),
    ("Panther", 896, 1216, [0.0, 0.5, 0.0]),
    ("Playground", 1080, 2048, [0.0, 0.7, 0.0]),
    ("Train", 1080, 2048, [0.0, 0.8, 0.0]),
    ("Auditorium", 1080, 2048, [0.0, 0.2, 0.0]),
    ("Ballroom", 1080, 2048, [0.0, 0.2, 0.0]),
    ("Courtroom", 1080, 2048, [0.0, 0.2, 0.0]),
    ("Museum", 1080, 2048, [0.0, 0.2, 0.0]),
    ("Palace", 1080, 2048, [0.0, 0.4, 0.0]),
    ("Temple", 1080, 2048, [0.0, 0.4, 0.0]),
];

impl Preset {
    /// The name used on the command line and in `infer.json`.
    pub fn name(self) -> &'static str {
        match self {
            Preset::Dtu => "dtu",
            Preset::Tanks => "tanks",
        }
    }

    /// The network of the preset (`N_t`, `D_s`, `r_s`).
    pub fn network(self) -> LamvsConfig {
        match self {
            Preset::Dtu => LamvsConfig::default(),
            Preset::Tanks => LamvsConfig::blended(),
        }
    }

    /// Test views `N'` (reference included).
    pub fn views(self) -> usize {
        match self {
            Preset::Dtu => 5,
            Preset::Tanks => 11,
        }
    }

    /// The preset's settings of scene `name`, before any override.
    pub fn scene(self, name: &str) -> SceneSettings {
        let base = SceneSettings {
            n_views: self.views(),
            max_h: 864,
            max_w: 1152,
            conf: DEFAULT_CONF,
            origin: format!("preset {}", self.name()),
        };
        if self == Preset::Tanks {
            if let Some(&(_, max_h, max_w, conf)) = TANKS_TABLE.iter().find(|e| e.0 == name) {
                return SceneSettings {
                    max_h,
                    max_w,
                    conf,
                    origin: "preset tanks, SPEC 9.6 table".into(),
                    ..base
                };
            }
        }
        base
    }
}

/// The settings that may differ from scene to scene.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneSettings {
    /// `N'`: views per sample, reference included (≥ 2). The model adapts
    /// any `N'` to its `N_t` (SPEC §5.4).
    pub n_views: usize,
    /// Network input limits in pixels (SPEC §8.1; the size is floored to
    /// multiples of 32 inside them).
    pub max_h: usize,
    pub max_w: usize,
    /// `(τ1, τ2, τ3)`: the confidence thresholds fusion should use for this
    /// scene (recorded in `infer.json`; inference itself does not use them).
    pub conf: [f32; 3],
    /// Where the values came from (preset, table, flags, file), for `infer.json`.
    pub origin: String,
}

/// Command-line values that replace the preset's for every scene.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SceneOverrides {
    pub n_views: Option<usize>,
    pub max_size: Option<(usize, usize)>,
}

/// One scene's entry of a `--scene-settings` file; absent keys keep the
/// value from the preset and the flags.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SceneEntry {
    pub n_views: Option<usize>,
    pub max_size: Option<(usize, usize)>,
    pub conf: Option<[f32; 3]>,
}

/// A `--scene-settings` file: scene folder name → entry.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SceneSettingsFile {
    pub path: PathBuf,
    pub entries: BTreeMap<String, SceneEntry>,
}

/// The effective settings of scene `name`.
pub fn resolve_scene(
    preset: Preset,
    overrides: &SceneOverrides,
    file: Option<&SceneSettingsFile>,
    name: &str,
) -> SceneSettings {
    let mut s = preset.scene(name);
    let mut origins = vec![s.origin.clone()];
    if let Some(v) = overrides.n_views {
        s.n_views = v;
        origins.push("--views".into());
    }
    if let Some((h, w)) = overrides.max_size {
        (s.max_h, s.max_w) = (h, w);
        origins.push("--max-size".into());
    }
    if let Some(entry) = file.and_then(|f| f.entries.get(name).map(|e| (f, e))) {
        let (f, e) = entry;
        if let Some(v) = e.n_views {
            s.n_views = v;
        }
        if let Some((h, w)) = e.max_size {
            (s.max_h, s.max_w) = (h, w);
        }
        if let Some(c) = e.conf {
            s.conf = c;
        }
        origins.push(format!("{} entry {name}", f.path.display()));
    }
    s.origin = origins.join(", then ");
    s
}

/// Checks `N'` and a size limit (shared by flags and the settings file).
fn check_views(views: usize) -> std::result::Result<usize, String> {
    if (2..=MAX_VIEWS).contains(&views) {
        Ok(views)
    } else {
        Err(format!(
            "expected 2 ..= {MAX_VIEWS} views (reference included), got {views}"
        ))
    }
}

fn check_size((h, w): (usize, usize)) -> std::result::Result<(usize, usize), String> {
    if (32..=MAX_SIDE).contains(&h) && (32..=MAX_SIDE).contains(&w) {
        Ok((h, w))
    } else {
        Err(format!(
            "expected sides of 32 ..= {MAX_SIDE} pixels (the network input is a multiple of 32), got {h}x{w}"
        ))
    }
}

/// Validates a `--views` value.
pub fn validate_views(views: usize) -> Result<usize> {
    check_views(views).map_err(|m| MvsError::invalid("views", m))
}

/// Validates a `--max-size` value.
pub fn validate_max_size(size: (usize, usize)) -> Result<(usize, usize)> {
    check_size(size).map_err(|m| MvsError::invalid("max_size", m))
}

/// Reads a `--scene-settings` JSON file:
///
/// ```json
/// { "Family":  { "max_size": "1080x2048", "views": 11, "conf": [0.0, 0.6, 0.0] },
///   "scan1":   { "views": 7 } }
/// ```
///
/// Keys are scene folder names; every field is optional. `max_size` is
/// `HxW` (pixels, sides 32 ..= 16384), `views` is `N'` (2 ..= 256), `conf`
/// three thresholds in `[0, 1]`. Unknown fields are errors naming the file,
/// the scene and the field; scenes not in the run are ignored.
pub fn read_scene_settings(path: &Path) -> Result<SceneSettingsFile> {
    let text = read_text(path)?;
    let value: serde_json::Value = serde_json::from_str(&text).map_err(|e| {
        MvsError::parse(
            path,
            format!("line {} column {}", e.line(), e.column()),
            format!("expected JSON: {e}"),
        )
    })?;
    let serde_json::Value::Object(scenes) = value else {
        return Err(MvsError::parse(
            path,
            "top level",
            "expected an object mapping scene names to settings",
        ));
    };
    let mut entries = BTreeMap::new();
    for (scene, fields) in scenes {
        let bad = |field: &str, what: String| {
            MvsError::parse(path, format!("scene `{scene}` field `{field}`"), what)
        };
        let serde_json::Value::Object(fields) = fields else {
            return Err(MvsError::parse(
                path,
                format!("scene `{scene}`"),
                "expected an object such as {\"max_size\": \"1080x2048\", \"views\": 11, \"conf\": [0.0, 0.6, 0.0]}",
            ));
        };
        let mut entry = SceneEntry::default();
        for (field, v) in &fields {
            match field.as_str() {
                "views" => {
                    let n = v
                        .as_u64()
                        .ok_or_else(|| bad(field, format!("expected an integer, got {v}")))?;
                    let n = usize::try_from(n).unwrap_or(usize::MAX);
                    entry.n_views = Some(check_views(n).map_err(|m| bad(field, m))?);
                }
                "max_size" => {
                    let s = v
                        .as_str()
                        .ok_or_else(|| bad(field, format!("expected a string \"HxW\", got {v}")))?;
                    let size = crate::io::parse_size(s).map_err(|m| bad(field, m))?;
                    entry.max_size = Some(check_size(size).map_err(|m| bad(field, m))?);
                }
                "conf" => {
                    let parsed = v.as_array().and_then(|a| {
                        (a.len() == 3)
                            .then(|| a.iter().map(|x| x.as_f64()).collect::<Option<Vec<f64>>>())
                            .flatten()
                    });
                    let c = parsed
                        .filter(|c| c.iter().all(|x| (0.0..=1.0).contains(x)))
                        .ok_or_else(|| {
                            bad(
                                field,
                                format!("expected three thresholds in [0, 1] (stage 1, stage 2, final), got {v}"),
                            )
                        })?;
                    entry.conf = Some([c[0] as f32, c[1] as f32, c[2] as f32]);
                }
                _ => {
                    return Err(bad(
                        field,
                        "unknown field; expected `max_size`, `views` or `conf`".into(),
                    ))
                }
            }
        }
        entries.insert(scene, entry);
    }
    Ok(SceneSettingsFile {
        path: path.to_path_buf(),
        entries,
    })
}

/// Which part of every scene's reference views this run takes: the views
/// at positions `k` (0-based, in `pair.txt` order, counting only reference
/// views with at least one source) with `k % count == index`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl Default for Shard {
    fn default() -> Self {
        Shard { index: 0, count: 1 }
    }
}

impl Shard {
    /// Parses `i/n` with `0 ≤ i < n`.
    pub fn parse(text: &str) -> std::result::Result<Shard, String> {
        let (i, n) = text
            .split_once('/')
            .ok_or_else(|| format!("expected i/n (e.g. 0/4), got `{text}`"))?;
        let parse = |s: &str| {
            s.trim()
                .parse::<usize>()
                .map_err(|_| format!("expected i/n with integers, got `{text}`"))
        };
        let (index, count) = (parse(i)?, parse(n)?);
        if count == 0 || index >= count {
            return Err(format!("expected 0 <= i < n, got {index}/{count}"));
        }
        Ok(Shard { index, count })
    }

    /// Whether position `k` belongs to this shard.
    pub fn takes(&self, k: usize) -> bool {
        k % self.count == self.index
    }
}

/// Run-wide settings of `lamvs infer`.
#[derive(Debug, Clone, PartialEq)]
pub struct InferSettings {
    /// Weights (safetensors with the official names).
    pub model: PathBuf,
    /// The preset the network and scene defaults came from (recorded).
    pub preset: Preset,
    /// The network; `train_views` must match the weights.
    pub network: LamvsConfig,
    /// Hypothesis list length `L` (SPEC §8.2). Default 192.
    pub num_depth: usize,
    /// Factor on the interval. Default 1.06.
    pub interval_scale: f64,
    /// Output root; scene `S` writes into `out/S/`.
    pub out: PathBuf,
    /// Reference views per forward pass (of equal size and depth step).
    pub batch: usize,
    pub shard: Shard,
    /// Only these reference view ids (all if `None`).
    pub ref_ids: Option<Vec<usize>>,
    /// Redo views whose outputs are complete.
    pub force: bool,
    /// Also write colour PNGs of every depth and confidence map.
    pub pictures: bool,
    /// A reference view whose `pair.txt` entry lists fewer than the `N' − 1`
    /// sources the run takes (but at least one) repeats its first source to
    /// fill them (the reference test loader's rule, SPEC §5.4) instead of
    /// being an error.
    pub pad_sources: bool,
}

impl InferSettings {
    /// Names the first bad field.
    pub fn validate(&self) -> Result<()> {
        self.network.validate()?;
        if self.batch == 0 || self.batch > 64 {
            return Err(MvsError::invalid(
                "batch",
                format!(
                    "expected 1 ..= 64 reference views per pass, got {}",
                    self.batch
                ),
            ));
        }
        if self.num_depth < 2 || self.num_depth > 100_000 {
            return Err(MvsError::invalid(
                "num_depth",
                format!("expected 2 ..= 100000, got {}", self.num_depth),
            ));
        }
        if !(self.interval_scale > 0.0 && self.interval_scale.is_finite()) {
            return Err(MvsError::invalid(
                "interval_scale",
                format!("expected a positive number, got {}", self.interval_scale),
            ));
        }
        if self.shard.count == 0 || self.shard.index >= self.shard.count {
            return Err(MvsError::invalid(
                "shard",
                format!(
                    "expected 0 <= i < n, got {}/{}",
                    self.shard.index, self.shard.count
                ),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tanks_table_and_precedence() {
        let family = Preset::Tanks.scene("Family");
        assert_eq!((family.max_h, family.max_w), (1080, 2048));
        assert_eq!(family.conf, [0.0, 0.6, 0.0]);
        assert_eq!(family.n_views, 11);
        let panther = Preset::Tanks.scene("Panther");
        assert_eq!((panther.max_h, panther.max_w), (896, 1216));
        // Not in the table, or the DTU preset: the defaults.
        let other = Preset::Tanks.scene("family");
        assert_eq!(
            (other.max_h, other.max_w, other.conf),
            (864, 1152, DEFAULT_CONF)
        );
        assert_eq!(Preset::Dtu.scene("Family").n_views, 5);

        let flags = SceneOverrides {
            n_views: Some(7),
            max_size: Some((512, 640)),
        };
        let mut file = SceneSettingsFile::default();
        file.entries.insert(
            "Family".into(),
            SceneEntry {
                max_size: Some((256, 320)),
                ..Default::default()
            },
        );
        let s = resolve_scene(Preset::Tanks, &flags, Some(&file), "Family");
        assert_eq!((s.n_views, s.max_h, s.max_w), (7, 256, 320));
        assert_eq!(s.conf, [0.0, 0.6, 0.0]);
        let s = resolve_scene(Preset::Tanks, &flags, Some(&file), "Horse");
        assert_eq!((s.n_views, s.max_h, s.max_w), (7, 512, 640));
    }

    #[test]
    fn shards_partition_positions() {
        let s = Shard::parse("1/3").unwrap();
        let taken: Vec<usize> = (0..8).filter(|&k| s.takes(k)).collect();
        assert_eq!(taken, vec![1, 4, 7]);
        assert!(Shard::parse("3/3").is_err());
        assert!(Shard::parse("0/0").is_err());
        assert!(Shard::parse("1").is_err());
    }
}
