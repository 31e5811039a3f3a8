//! `--lab-config FILE`: the laboratory every certificate names (service-contract.md
//! "STOP is never refused; an issued certificate never changes"). TOML, every key
//! optional, unknown keys refused (naming them) so a misspelt key is not silently lost:
//!
//! ```toml
//! [lab]
//! name = "Inertial Lab, Example Institute"
//! address = "1 Example Road, Town"
//! [table]            # the table's own calibration (traceability of angle and rate)
//! certificate = "CAL-2026-0117"
//! due = "2027-03-01"
//! [method]
//! name = "Lever-arm calibration on a three-axis table"
//! revision = "B"
//! ```

use std::path::PathBuf;
use std::str::FromStr;

use serde::Deserialize;

#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LabConfig {
    #[serde(default)]
    pub lab: LabSection,
    #[serde(default)]
    pub table: TableSection,
    #[serde(default)]
    pub method: MethodSection,
}

#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LabSection {
    pub name: Option<String>,
    pub address: Option<String>,
}

#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TableSection {
    /// The table's calibration certificate id.
    pub certificate: Option<String>,
    /// When the table's calibration is due.
    pub due: Option<String>,
}

#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MethodSection {
    pub name: Option<String>,
    pub revision: Option<String>,
}

impl LabConfig {
    pub fn from_toml(text: &str) -> Result<LabConfig, String> {
        let c: LabConfig = toml::from_str(text).map_err(|e| e.to_string())?;
        for (key, v) in [
            ("lab.name", &c.lab.name),
            ("lab.address", &c.lab.address),
            ("table.certificate", &c.table.certificate),
            ("table.due", &c.table.due),
            ("method.name", &c.method.name),
            ("method.revision", &c.method.revision),
        ] {
            if let Some(v) = v {
                if v.chars().count() > 300 {
                    return Err(format!("{key}: at most 300 characters"));
                }
                // An address may span lines; nothing else may hold control characters.
                if v.chars()
                    .any(|c| c.is_control() && !(key == "lab.address" && c == '\n'))
                {
                    return Err(format!("{key}: control characters are not allowed"));
                }
            }
        }
        Ok(c)
    }
}

/// A `--lab-config` file, parsed when the flags are.
#[derive(Debug, Clone, PartialEq)]
pub struct LabFile {
    pub path: PathBuf,
    pub config: LabConfig,
}

impl FromStr for LabFile {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let path = PathBuf::from(s);
        let text = std::fs::read_to_string(&path)
            .map_err(|e| format!("reading the lab config {}: {e}", path.display()))?;
        let config = LabConfig::from_toml(&text)
            .map_err(|e| format!("lab config {}: {e}", path.display()))?;
        Ok(LabFile { path, config })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_every_section_and_names_an_unknown_key() {
        let c = LabConfig::from_toml(
            "[lab]\nname = \"L\"\naddress = \"A\"\n[table]\ncertificate = \"C-1\"\ndue = \"2027-01-01\"\n\
             [method]\nname = \"M\"\nrevision = \"3\"\n",
        )
        .unwrap();
        assert_eq!(c.lab.name.as_deref(), Some("L"));
        assert_eq!(c.table.due.as_deref(), Some("2027-01-01"));
        assert_eq!(c.method.revision.as_deref(), Some("3"));
        let e = LabConfig::from_toml("[lab]\nnmae = \"L\"\n").unwrap_err();
        assert!(e.contains("nmae"), "{e}");
        assert_eq!(LabConfig::from_toml("").unwrap(), LabConfig::default());
    }
}
