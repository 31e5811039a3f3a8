//! How a table's controller axes are wired to the method's gimbals
//! (`service-contract.md` "The table's wiring"): for each role (outer α, middle β,
//! inner γ) the controller axis that drives it, its sign and its zero offset, with
//! `controller_deg = zero_offset_deg + sign · gimbal_deg`.
//!
//! The TOML is the contract's (`[outer]`, `[middle]`, `[inner]`, each with
//! `controller_axis`, `sign`, `zero_offset_deg`; a missing section or key keeps its
//! default). The station reads its `--table-geometry FILE` with [`Wiring::from_toml`];
//! the simulator (`[table.wiring]` of a `SimConfig`, `table-sim --table-geometry FILE`)
//! is wired with the same type, so a rewired simulator checks the station's conversion.

use serde::{Deserialize, Serialize};

/// One role's wiring.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AxisWiring {
    /// Controller axis 1..=3 (`table-protocol.md`).
    pub controller_axis: u8,
    /// +1 or −1.
    pub sign: f64,
    /// Controller angle at gimbal angle 0, deg.
    pub zero_offset_deg: f64,
}

/// The three roles' wiring. Default: outer = 1, middle = 2, inner = 3, positive, no
/// offset (`calibration-method.md`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Wiring {
    pub outer: AxisWiring,
    pub middle: AxisWiring,
    pub inner: AxisWiring,
}

/// The roles in order, with their TOML section names.
pub const ROLES: [&str; 3] = ["outer", "middle", "inner"];

impl Default for Wiring {
    fn default() -> Self {
        let m = |a| AxisWiring {
            controller_axis: a,
            sign: 1.0,
            zero_offset_deg: 0.0,
        };
        Wiring {
            outer: m(1),
            middle: m(2),
            inner: m(3),
        }
    }
}

/// A wiring description that cannot be used; the message names the key
/// (e.g. `middle.sign must be +1 or -1`).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct WiringError(pub String);

fn num(v: &toml::Value) -> Option<f64> {
    match v {
        toml::Value::Integer(i) => Some(*i as f64),
        toml::Value::Float(f) => Some(*f),
        _ => None,
    }
}

impl Wiring {
    /// Parses the contract's TOML text (see the module doc) and validates it.
    pub fn from_toml(text: &str) -> Result<Wiring, WiringError> {
        let table: toml::Table = text
            .parse()
            .map_err(|e: toml::de::Error| WiringError(format!("not valid TOML: {e}")))?;
        Self::from_table(&table)
    }

    /// As [`Wiring::from_toml`], from an already parsed TOML table.
    pub fn from_table(table: &toml::Table) -> Result<Wiring, WiringError> {
        let mut w = Wiring::default();
        for (key, value) in table {
            let Some(role) = ROLES.iter().position(|r| r == key) else {
                return Err(WiringError(format!(
                    "{key}: unknown section (expected [outer], [middle] or [inner])"
                )));
            };
            let toml::Value::Table(section) = value else {
                return Err(WiringError(format!(
                    "{key} must be a section ([{key}]) with controller_axis, sign, zero_offset_deg"
                )));
            };
            let m = w.role_mut(role);
            for (k, v) in section {
                match k.as_str() {
                    "controller_axis" => match v {
                        toml::Value::Integer(i) if (1..=3).contains(i) => {
                            m.controller_axis = *i as u8
                        }
                        _ => {
                            return Err(WiringError(format!(
                                "{key}.controller_axis must be 1, 2 or 3 (got {v})"
                            )));
                        }
                    },
                    "sign" => match num(v) {
                        Some(s) if s == 1.0 || s == -1.0 => m.sign = s,
                        _ => {
                            return Err(WiringError(format!(
                                "{key}.sign must be +1 or -1 (got {v})"
                            )));
                        }
                    },
                    "zero_offset_deg" => match num(v) {
                        Some(z) if z.is_finite() && z.abs() <= 360.0 => m.zero_offset_deg = z,
                        _ => {
                            return Err(WiringError(format!(
                                "{key}.zero_offset_deg must be a number of degrees within ±360 (got {v})"
                            )));
                        }
                    },
                    other => {
                        return Err(WiringError(format!(
                            "{key}.{other}: unknown key (expected controller_axis, sign, zero_offset_deg)"
                        )));
                    }
                }
            }
        }
        w.validate()?;
        Ok(w)
    }

    /// Reads and parses a file; errors name the file and the key.
    pub fn load(path: &std::path::Path) -> Result<Wiring, WiringError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| WiringError(format!("{}: {e}", path.display())))?;
        Self::from_toml(&text).map_err(|e| WiringError(format!("{}: {e}", path.display())))
    }

    /// Checks every role's values and that no controller axis drives two roles.
    pub fn validate(&self) -> Result<(), WiringError> {
        let maps = self.roles();
        for (role, m) in ROLES.iter().zip(maps) {
            if !(1..=3).contains(&m.controller_axis) {
                return Err(WiringError(format!(
                    "{role}.controller_axis must be 1, 2 or 3 (got {})",
                    m.controller_axis
                )));
            }
            if m.sign != 1.0 && m.sign != -1.0 {
                return Err(WiringError(format!(
                    "{role}.sign must be +1 or -1 (got {})",
                    m.sign
                )));
            }
            if !(m.zero_offset_deg.is_finite() && m.zero_offset_deg.abs() <= 360.0) {
                return Err(WiringError(format!(
                    "{role}.zero_offset_deg must be a number of degrees within ±360 (got {})",
                    m.zero_offset_deg
                )));
            }
        }
        for i in 0..3 {
            for j in i + 1..3 {
                if maps[i].controller_axis == maps[j].controller_axis {
                    return Err(WiringError(format!(
                        "{}.controller_axis and {}.controller_axis are both {}: each role needs its own controller axis",
                        ROLES[i], ROLES[j], maps[i].controller_axis
                    )));
                }
            }
        }
        Ok(())
    }

    /// Outer, middle, inner.
    pub fn roles(&self) -> [AxisWiring; 3] {
        [self.outer, self.middle, self.inner]
    }

    fn role_mut(&mut self, role: usize) -> &mut AxisWiring {
        match role {
            0 => &mut self.outer,
            1 => &mut self.middle,
            _ => &mut self.inner,
        }
    }

    /// The role (0 outer, 1 middle, 2 inner) of controller axis index `i` (0-based).
    pub fn role_of_index(&self, i: usize) -> usize {
        self.roles()
            .iter()
            .position(|m| usize::from(m.controller_axis) == i + 1)
            .unwrap_or(i)
    }

    /// 0-based controller index of the outer (continuous, spun) axis.
    pub fn outer_index(&self) -> usize {
        usize::from(self.outer.controller_axis.clamp(1, 3) - 1)
    }

    /// The contract's TOML for this wiring.
    pub fn to_toml(&self) -> String {
        let mut s = String::new();
        for (role, m) in ROLES.iter().zip(self.roles()) {
            s.push_str(&format!(
                "[{role}]\ncontroller_axis = {}\nsign = {}\nzero_offset_deg = {:?}\n",
                m.controller_axis, m.sign as i64, m.zero_offset_deg
            ));
        }
        s
    }
}

impl<'de> Deserialize<'de> for Wiring {
    /// The contract's shape, with its defaults and its named errors.
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let table = toml::Table::deserialize(d)?;
        Wiring::from_table(&table).map_err(serde::de::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn contract_example_and_missing_sections_keep_defaults() {
        let w = Wiring::from_toml(
            "[outer]\ncontroller_axis = 3\nsign = 1\nzero_offset_deg = 0.0\n\
             [inner]\ncontroller_axis = 1\nsign = -1\nzero_offset_deg = 12.5\n",
        )
        .unwrap();
        assert_eq!(w.outer.controller_axis, 3);
        assert_eq!(w.middle, Wiring::default().middle);
        assert_eq!(w.inner.sign, -1.0);
        assert_eq!(w.inner.zero_offset_deg, 12.5);
        assert_eq!(w.role_of_index(0), 2);
        assert_eq!(w.outer_index(), 2);
        assert_eq!(Wiring::from_toml("").unwrap(), Wiring::default());
        // A section with some keys keeps the others' defaults.
        let w = Wiring::from_toml("[middle]\nsign = -1\n").unwrap();
        assert_eq!(w.middle.controller_axis, 2);
        assert_eq!(w.middle.sign, -1.0);
        // Round trip.
        assert_eq!(Wiring::from_toml(&w.to_toml()).unwrap(), w);
    }

    #[test]
    fn bad_files_name_the_key() {
        let cases = [
            ("[middle]\nsign = 2\n", "middle.sign must be +1 or -1"),
            (
                "[middle]\nsign = \"minus\"\n",
                "middle.sign must be +1 or -1",
            ),
            (
                "[outer]\ncontroller_axis = 4\n",
                "outer.controller_axis must be 1, 2 or 3",
            ),
            (
                "[inner]\nzero_offset_deg = \"x\"\n",
                "inner.zero_offset_deg",
            ),
            ("[inner]\nzero = 1\n", "inner.zero: unknown key"),
            ("[upper]\nsign = 1\n", "upper: unknown section"),
            (
                "[outer]\ncontroller_axis = 2\n",
                "outer.controller_axis and middle.controller_axis are both 2",
            ),
            ("[outer\n", "not valid TOML"),
        ];
        for (text, words) in cases {
            let e = Wiring::from_toml(text).unwrap_err().to_string();
            assert!(e.contains(words), "{text:?}: {e}");
        }
        let e = Wiring::load(std::path::Path::new("/nonexistent/geo.toml")).unwrap_err();
        assert!(e.to_string().contains("/nonexistent/geo.toml"), "{e}");
    }
}
