//! `--table-geometry FILE`: the table's wiring (`service-contract.md` "The table's
//! wiring"), read and validated when the flags are parsed (a bad file stops the station
//! with an error naming the key), and the solver's [`TableGeometry`] built from it.
//!
//! `controller_deg = zero_offset_deg + sign · gimbal_deg`, exactly
//! `calib_solver::geometry::AxisMap`'s convention; plans stay in gimbal angles.

use std::path::PathBuf;
use std::str::FromStr;

use calib_solver::geometry::{AxisMap, TableGeometry};
use table_driver::table::{AxisWiring, Wiring};

/// A `--table-geometry` file, parsed.
#[derive(Debug, Clone, PartialEq)]
pub struct GeometryFile {
    pub path: PathBuf,
    pub wiring: Wiring,
}

impl FromStr for GeometryFile {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let path = PathBuf::from(s);
        let wiring = Wiring::load(&path).map_err(|e| e.to_string())?;
        Ok(GeometryFile { path, wiring })
    }
}

fn map(w: AxisWiring) -> AxisMap {
    AxisMap {
        controller_axis: w.controller_axis,
        sign: w.sign,
        zero_offset_deg: w.zero_offset_deg,
    }
}

/// The solver's geometry for a wiring.
pub fn to_solver(w: &Wiring) -> TableGeometry {
    TableGeometry {
        outer: map(w.outer),
        middle: map(w.middle),
        inner: map(w.inner),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_solver_geometry_follows_the_contract_formula() {
        let w = Wiring::from_toml(
            "[outer]\ncontroller_axis = 3\n[middle]\nsign = -1\nzero_offset_deg = 5\n\
             [inner]\ncontroller_axis = 1\nzero_offset_deg = -10\n",
        )
        .unwrap();
        let g = to_solver(&w);
        g.validate().unwrap();
        // controller_deg = zero_offset_deg + sign · gimbal_deg, per role.
        let c = g.controller_deg(30.0, 45.0, 20.0);
        assert_eq!(c[2], 30.0); // outer on axis 3
        assert_eq!(c[1], 5.0 - 45.0); // middle on axis 2, negative, offset 5
        assert_eq!(c[0], -10.0 + 20.0); // inner on axis 1, offset −10
        assert_eq!(g.gimbal_deg(c), [30.0, 45.0, 20.0]);
        assert_eq!(g.outer_rate_command(90.0), (3, 90.0));
        assert_eq!(to_solver(&Wiring::default()), TableGeometry::default());
    }

    #[test]
    fn a_bad_file_names_the_key() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("geo.toml");
        std::fs::write(&p, "[middle]\nsign = 2\n").unwrap();
        let e = p.to_str().unwrap().parse::<GeometryFile>().unwrap_err();
        assert!(e.contains("middle.sign must be +1 or -1"), "{e}");
        std::fs::write(&p, "[outer]\ncontroller_axis = 3\n").unwrap();
        let e = p.to_str().unwrap().parse::<GeometryFile>().unwrap_err();
        assert!(e.contains("both 3"), "{e}");
    }

    #[test]
    fn the_shipped_examples_load() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples");
        let g: GeometryFile = root
            .join("table-geometry.toml")
            .to_str()
            .unwrap()
            .parse()
            .unwrap();
        assert_eq!(g.wiring.outer.controller_axis, 3);
        assert_eq!(g.wiring.middle.sign, -1.0);
        let sim = table_driver::sim::SimConfig::load(&root.join("sim-config.toml")).unwrap();
        assert_eq!(sim.seed, 7);
        assert_eq!(sim.table.tilt_arcsec, 20.0);
    }
}
