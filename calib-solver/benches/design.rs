//! Plan designer: design time for a 1 h budget, and the predicted worst expanded U of
//! the design against the time budget (the tactical MEMS: 35 µg/√Hz, 2 µg/√s,
//! at 200 and 300 °/s), beside the default plan under the same model.
//!
//! `cargo bench -p calib-solver --bench design`

use std::time::Instant;

use calib_solver::design::{DesignLimits, design};
use calib_solver::predict::NoiseModel;
use calib_solver::{ImuLayout, TableGeometry, TypeBInputs};

fn main() {
    let noise = NoiseModel {
        rate_hz: 1000.0,
        noise_density_ug_rthz: 35.0,
        bias_random_walk_ug_rts: 2.0,
    };
    let (imu, g, tb) = (
        ImuLayout::default(),
        TableGeometry::default(),
        TypeBInputs::default(),
    );
    let t = Instant::now();
    let d = design(&imu, &g, &noise, &tb, 3600.0, &DesignLimits::default()).expect("design");
    println!(
        "design for a 3600 s budget: {:.3} s wall, {} candidates predicted",
        t.elapsed().as_secs_f64(),
        d.candidates
    );
    for max_rate in [200.0, 300.0] {
        let limits = DesignLimits {
            max_rate_dps: max_rate,
            ..DesignLimits::default()
        };
        println!("\nmax rate {max_rate} °/s, white 35 µg/√Hz, bias walk 2 µg/√s:");
        println!(
            "{:>8} {:>10} {:>9} {:>6} {:>4} {:>6} {:>6} {:>5} {:>7}  limited by",
            "budget_s", "worst_U_mm", "plan_s", "rate", "revs", "dwell", "az", "cyc", "t_ms"
        );
        for budget in [300.0, 450.0, 600.0, 900.0, 1200.0, 1800.0, 2700.0, 3600.0] {
            let t = Instant::now();
            match design(&imu, &g, &noise, &tb, budget, &limits) {
                Ok(d) => println!(
                    "{budget:>8.0} {:>10.4} {:>9.0} {:>6.0} {:>4} {:>6.1} {:>6} {:>5} {:>7.0}  {} (white {:.0} %, drift {:.0} %, Type B {:.0} %)",
                    d.worst_expanded_mm,
                    d.predicted.duration_s,
                    d.plan.rate_dps,
                    d.plan.revolutions,
                    d.plan.static_dwell_s,
                    d.plan.azimuths,
                    d.plan.positions.len() / 5,
                    t.elapsed().as_secs_f64() * 1e3,
                    d.limiting.term,
                    100.0 * d.limiting.shares.white_noise,
                    100.0 * d.limiting.shares.bias_drift,
                    100.0 * d.limiting.shares.type_b,
                ),
                Err(e) => println!("{budget:>8.0} {e}"),
            }
        }
        println!(
            "default plan: worst U {:.4} mm in {:.0} s",
            d.default_plan.worst_expanded_mm, d.default_plan.duration_s
        );
    }
}
