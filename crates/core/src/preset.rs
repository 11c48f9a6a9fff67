//! Model size presets shared by every method: each method maps them onto its own config.

use serde::{Deserialize, Serialize};

/// Model size presets.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// Reference sizes.
    Paper,
    /// CPU-sized.
    Small,
    /// Tests.
    Tiny,
}

impl Preset {
    pub fn parse(name: &str) -> Option<Preset> {
        match name {
            "paper" => Some(Preset::Paper),
            "small" => Some(Preset::Small),
            "tiny" => Some(Preset::Tiny),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Preset::Paper => "paper",
            Preset::Small => "small",
            Preset::Tiny => "tiny",
        }
    }
}

impl std::fmt::Display for Preset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Preset {
    type Err = String;
    fn from_str(s: &str) -> Result<Preset, String> {
        Preset::parse(s).ok_or_else(|| {
            format!("unknown preset '{s}', expected small or paper (or tiny, for tests)")
        })
    }
}
