//! A run and its steps as every layer sees them: states, kinds, a step's record and
//! statistics, and the plan stored with a run.
//!
//! The spellings (serde, [`std::fmt::Display`], `as_str`, [`std::str::FromStr`]) are the
//! contract's and the database's (`runs.state`, `runs.kind`, `steps.kind`,
//! `steps.state`): storage writes `as_str()` and reads with `FromStr`.

use calib_solver::{Plan, RotationStats, StaticStats};
use serde::{Deserialize, Serialize};

/// A stored spelling this version does not know (a newer station's, or a damaged row).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown {what} {value:?}")]
pub struct UnknownName {
    pub what: &'static str,
    pub value: String,
}

/// `as_str`, `Display`, `FromStr` and `TryFrom<String>` from one table of spellings.
macro_rules! spelled {
    ($ty:ident, $what:literal, { $($variant:ident => $name:literal),+ $(,)? }) => {
        impl $ty {
            pub fn as_str(self) -> &'static str {
                match self {
                    $($ty::$variant => $name),+
                }
            }
        }

        impl std::fmt::Display for $ty {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(self.as_str())
            }
        }

        impl std::str::FromStr for $ty {
            type Err = UnknownName;
            fn from_str(s: &str) -> Result<Self, UnknownName> {
                match s {
                    $($name => Ok($ty::$variant),)+
                    _ => Err(UnknownName { what: $what, value: s.to_string() }),
                }
            }
        }

        impl TryFrom<String> for $ty {
            type Error = UnknownName;
            fn try_from(s: String) -> Result<Self, UnknownName> {
                s.parse()
            }
        }
    };
}

/// A run's state (service-contract.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
#[schema(as = RunStateName)]
pub enum RunState {
    Pending,
    Running,
    Solving,
    Completed,
    Failed,
    Aborted,
    Interrupted,
}

spelled!(RunState, "run state", {
    Pending => "pending",
    Running => "running",
    Solving => "solving",
    Completed => "completed",
    Failed => "failed",
    Aborted => "aborted",
    Interrupted => "interrupted",
});

impl RunState {
    pub fn is_terminal(self) -> bool {
        matches!(
            self,
            RunState::Completed | RunState::Failed | RunState::Aborted | RunState::Interrupted
        )
    }
}

/// What a step measures: one static azimuth, or the rotation of a position (a noise
/// run's one recording at rest is a `static` step).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
#[schema(as = StepKindName)]
pub enum StepKind {
    Static,
    Rotation,
}

spelled!(StepKind, "step kind", {
    Static => "static",
    Rotation => "rotation",
});

/// A step's state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
#[schema(as = StepStateName)]
pub enum StepState {
    Pending,
    Running,
    Done,
}

spelled!(StepState, "step state", {
    Pending => "pending",
    Running => "running",
    Done => "done",
});

/// A run's kind (migration 0004's `runs.kind`): a lever-arm calibration or a noise
/// recording.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
#[schema(as = RunKindName)]
pub enum RunKind {
    LeverArm,
    Noise,
}

spelled!(RunKind, "run kind", {
    LeverArm => "lever_arm",
    Noise => "noise",
});

/// A finished step's statistics as persisted (so a resume reuses them).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum StepStats {
    Static(StaticStats),
    Rotation(RotationStats),
    /// A noise run's recording (its figures are the run's result).
    Noise {
        block_samples: u64,
    },
}

/// One step of a run as stored (`steps` row), its statistics decoded.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepRow {
    pub index: i64,
    pub position: i64,
    pub gamma_deg: f64,
    pub beta_deg: f64,
    pub kind: StepKind,
    pub azimuth_deg: Option<f64>,
    pub state: StepState,
    pub first_index: Option<i64>,
    pub last_index: Option<i64>,
    pub samples: i64,
    pub lost: i64,
    /// A finished step's statistics (absent while pending, or unreadable by this
    /// version: the step is shown, a solve names it as lacking statistics).
    pub stats: Option<StepStats>,
}

/// The plan stored with a run (`runs.plan_json`), as `GET /api/runs/{id}` shows it: a
/// lever-arm run's plan, or what a noise run records.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(untagged)]
pub enum RunPlan {
    Noise(NoisePlan),
    LeverArm(Plan),
}

/// A noise run's "plan": the IMU at rest for `duration_s` of the sample clock.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NoisePlan {
    /// Always `noise`.
    pub kind: NoiseKind,
    pub duration_s: f64,
}

impl NoisePlan {
    pub fn new(duration_s: f64) -> NoisePlan {
        NoisePlan {
            kind: NoiseKind::Noise,
            duration_s,
        }
    }
}

/// The one spelling of a noise plan's `kind`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum NoiseKind {
    Noise,
}

impl RunPlan {
    /// A lever-arm run's plan (`None` for a noise run).
    pub fn lever_arm(&self) -> Option<&Plan> {
        match self {
            RunPlan::LeverArm(p) => Some(p),
            RunPlan::Noise(_) => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spellings_round_trip_and_unknown_ones_are_named() {
        for s in [
            RunState::Pending,
            RunState::Running,
            RunState::Solving,
            RunState::Completed,
            RunState::Failed,
            RunState::Aborted,
            RunState::Interrupted,
        ] {
            assert_eq!(s.as_str().parse::<RunState>(), Ok(s));
            assert_eq!(serde_json::to_value(s).unwrap(), s.as_str());
        }
        assert_eq!("lever_arm".parse::<RunKind>(), Ok(RunKind::LeverArm));
        assert_eq!(
            "done".parse::<StepState>().map(StepState::as_str),
            Ok("done")
        );
        let e = "paused".parse::<RunState>().unwrap_err();
        assert_eq!(e.to_string(), "unknown run state \"paused\"");
    }

    #[test]
    fn stored_plans_read_back_as_written() {
        let noise = r#"{"kind":"noise","duration_s":600.0}"#;
        let p: RunPlan = serde_json::from_str(noise).unwrap();
        assert_eq!(p, RunPlan::Noise(NoisePlan::new(600.0)));
        assert_eq!(serde_json::to_string(&p).unwrap(), noise);
        let lever = serde_json::to_string(&Plan::default()).unwrap();
        let p: RunPlan = serde_json::from_str(&lever).unwrap();
        assert_eq!(p.lever_arm(), Some(&Plan::default()));
        assert_eq!(serde_json::to_string(&p).unwrap(), lever);
        assert!(serde_json::from_str::<RunPlan>(r#"{"kind":"other"}"#).is_err());
    }
}
