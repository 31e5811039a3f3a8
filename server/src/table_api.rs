//! The table outside a run (`service-contract.md` "The table outside a run"): manual
//! move, rate, stop, home and park over REST (`--park-deg` is `config::ParkDeg`).
//!
//! Every command goes through the station's one table client task (the same
//! `TableHandle` runs use), so nothing else talks to the controller meanwhile. Each
//! handler holds the run slot while it talks to the table ([`crate::run::RunManager::when_idle`]),
//! so a run cannot start in the middle of a manual command. Replies: `202` once the
//! controller accepted every line (progress shows in `GET /api/station`), `409` while a
//! run is active (stop excepted: it aborts the run), `422` for a bad body or a refusal
//! (the controller's `!`/`#` text quoted), `503` while the table is disconnected.

use axum::Json;
use axum::extract::State;
use axum::http::StatusCode;
use serde::{Deserialize, Serialize};
use table_driver::table::{Axis, AxisSel, Command, Mode, TableError, TableHandle};
use utoipa::ToSchema;

use crate::AppState;
use crate::error::{ApiError, ErrorBody, JsonBody};

// ---------------------------------------------------------------------------------
// Bodies

/// `POST /api/table/move`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct MoveRequest {
    /// Controller axis 1..3.
    pub axis: u8,
    /// Target controller angle, deg.
    pub deg: f64,
    /// Move velocity, deg/s (default: the controller's).
    pub vel_dps: Option<f64>,
}

/// `POST /api/table/rate`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RateRequest {
    /// Controller axis 1..3.
    pub axis: u8,
    /// Rate, deg/s (signed).
    pub dps: f64,
    /// Acceleration to reach it, deg/s² (default: the controller's).
    pub acc_dps2: Option<f64>,
}

/// `POST /api/table/stop` and `/home`: one axis, or every axis when absent.
#[derive(Debug, Clone, Default, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct AxisRequest {
    pub axis: Option<u8>,
}

/// `POST /api/table/park`: no fields.
#[derive(Debug, Clone, Default, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ParkRequest {}

/// `202` body: what the controller accepted.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct Accepted {
    /// The command lines sent, in order, each answered `%`.
    pub commands: Vec<String>,
    /// The run this stop aborted, if one was active.
    pub aborted_run: Option<String>,
}

// ---------------------------------------------------------------------------------
// Helpers

fn axis(n: u8) -> Result<Axis, ApiError> {
    Axis::from_number(n)
        .ok_or_else(|| ApiError::invalid("axis", format!("axis {n}: must be 1, 2 or 3")))
}

fn axis_sel(n: Option<u8>) -> Result<AxisSel, ApiError> {
    Ok(match n {
        Some(n) => AxisSel::One(axis(n)?),
        None => AxisSel::All,
    })
}

/// A table error as the HTTP reply of a manual command.
fn table_error(cmd: &Command, e: TableError) -> ApiError {
    match e {
        TableError::Rejected { code, text } => ApiError::Invalid {
            field: None,
            message: format!("the table refused {cmd}: !{code},{text}"),
        },
        TableError::Fault { code, text } => ApiError::Invalid {
            field: None,
            message: format!(
                "the table refused {cmd}: #{code},{text} (a latched fault: clear it with \
                 POST /api/table/clear once its cause is removed)"
            ),
        },
        TableError::InvalidArgument(m) => ApiError::Invalid {
            field: None,
            message: m,
        },
        TableError::Disconnected => ApiError::Unavailable("the table is disconnected".into()),
        other => ApiError::Unavailable(format!("table: {cmd}: {other}")),
    }
}

fn require_connected(table: &TableHandle) -> Result<(), ApiError> {
    if table.is_connected() {
        return Ok(());
    }
    let why = table
        .snapshot()
        .last_error
        .unwrap_or_else(|| "disconnected".into());
    Err(ApiError::Unavailable(format!(
        "the table is disconnected: {why}"
    )))
}

/// Sends `cmds` in order, stopping at the first that is not accepted.
async fn send_all(table: &TableHandle, cmds: &[Command]) -> Result<Vec<String>, ApiError> {
    let mut sent = Vec::with_capacity(cmds.len());
    for cmd in cmds {
        table.command(*cmd).await.map_err(|e| table_error(cmd, e))?;
        sent.push(cmd.to_string());
    }
    Ok(sent)
}

/// Sends `cmds` while no run is active (`409` otherwise).
async fn manual(
    state: &AppState,
    cmds: Vec<Command>,
) -> Result<(StatusCode, Json<Accepted>), ApiError> {
    let table = state.devices.table.clone();
    require_connected(&table)?;
    let sent = state
        .runs
        .when_idle(async { send_all(&table, &cmds).await })
        .await
        .map_err(|id| {
            ApiError::Conflict(format!(
                "run {id} is active: the table is the run's until it ends (POST /api/table/stop aborts it)"
            ))
        })??;
    tracing::info!(commands = ?sent, "manual table command");
    Ok((
        StatusCode::ACCEPTED,
        Json(Accepted {
            commands: sent,
            aborted_run: None,
        }),
    ))
}

fn finite(field: &str, v: f64) -> Result<(), ApiError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(ApiError::invalid(
            field,
            format!("{field} must be a finite number"),
        ))
    }
}

// ---------------------------------------------------------------------------------
// Limits, and commands that change nothing when refused

/// The table's travel limits as the station knows them: the table protocol's angle
/// ranges (`POS?`: the continuous axis, the one wired as outer, in [0, 360) and
/// commanded within ±360°; the limited axes in (−180, 180]) and `--max-rate-dps`.
/// The controller may refuse tighter limits of its own (`!3,OUT OF RANGE`); what was
/// changed for that command is then undone.
#[derive(Debug, Clone, Copy)]
struct Limits {
    /// Controller axis (1..3) that turns without end (the one wired as outer).
    continuous: u8,
    max_rate_dps: f64,
}

/// Largest |target| of the continuous axis, deg.
const CONTINUOUS_DEG: f64 = 360.0;
/// Largest |target| of a limited axis, deg: the protocol's (−180, 180].
const LIMITED_DEG: f64 = 180.0;

impl Limits {
    fn of(state: &AppState) -> Limits {
        Limits {
            continuous: state.config.geometry().outer.controller_axis,
            max_rate_dps: state.config.max_rate_dps,
        }
    }

    fn is_continuous(&self, a: Axis) -> bool {
        a.number() == self.continuous
    }

    /// A move target of `a`, in the range of its axis.
    fn check_target(&self, field: &str, a: Axis, deg: f64) -> Result<(), ApiError> {
        finite(field, deg)?;
        let n = a.number();
        if self.is_continuous(a) {
            if deg.abs() > CONTINUOUS_DEG {
                return Err(ApiError::invalid(
                    field,
                    format!(
                        "{field} {deg}° is beyond the travel of axis {n}: the continuous axis \
                         takes targets within ±{CONTINUOUS_DEG}°"
                    ),
                ));
            }
        } else if !(deg > -LIMITED_DEG && deg <= LIMITED_DEG) {
            return Err(ApiError::invalid(
                field,
                format!(
                    "{field} {deg}° is beyond the travel limits of axis {n}: (−{LIMITED_DEG}°, \
                     {LIMITED_DEG}°] (a limited axis, table-protocol.md)"
                ),
            ));
        }
        Ok(())
    }

    /// A speed (move velocity or rate), within `--max-rate-dps`.
    fn check_speed(&self, field: &str, v: f64, positive: bool) -> Result<(), ApiError> {
        finite(field, v)?;
        if positive && v <= 0.0 {
            return Err(ApiError::invalid(
                field,
                format!("{field} {v} °/s must be positive"),
            ));
        }
        if v.abs() > self.max_rate_dps {
            return Err(ApiError::invalid(
                field,
                format!(
                    "{field} {v} °/s is above the table's rate limit of {} °/s \
                     (--max-rate-dps)",
                    self.max_rate_dps
                ),
            ));
        }
        Ok(())
    }
}

/// An axis as found before a manual command changes it.
#[derive(Debug, Clone, Copy)]
struct Before {
    axis: Axis,
    /// `None`: neither POS nor RATE (the Acutrol3000's `OFF`, interlock open): no mode
    /// to put back; disabling the axis again restores it.
    mode: Option<Mode>,
    enabled: bool,
}

/// Reads each axis (`MODE?`, `STAT?`) before a command changes it, so that a refusal
/// can be undone.
async fn before(table: &TableHandle, wanted: &[(Axis, Mode)]) -> Result<Vec<Before>, ApiError> {
    let mut out = Vec::with_capacity(wanted.len());
    for &(a, _) in wanted {
        let q = |c: Command| move |e| table_error(&c, e);
        let mode = match table
            .command(Command::QueryMode(a))
            .await
            .map_err(q(Command::QueryMode(a)))?
            .as_str()
        {
            "POS" => Some(Mode::Pos),
            "RATE" => Some(Mode::Rate),
            _ => None,
        };
        let st = table.status(a).await.map_err(q(Command::QueryStatus(a)))?;
        out.push(Before {
            axis: a,
            mode,
            enabled: st.enabled(),
        });
    }
    Ok(out)
}

/// Sends `cmds` in order; if one is refused, undoes what the accepted ones changed
/// (motions stopped, modes switched back, axes enabled for it disabled again) and
/// returns the refusal, saying what was undone.
async fn send_undoing(
    table: &TableHandle,
    found: &[Before],
    cmds: &[Command],
) -> Result<Vec<String>, ApiError> {
    let mut sent = Vec::with_capacity(cmds.len());
    for (i, cmd) in cmds.iter().enumerate() {
        if let Err(e) = table.command(*cmd).await {
            let err = table_error(cmd, e);
            let undone = undo(table, found, &cmds[..i]).await;
            return Err(match err {
                ApiError::Invalid { field, message } => ApiError::Invalid {
                    field,
                    message: format!("{message}; {undone}"),
                },
                other => other,
            });
        }
        sent.push(cmd.to_string());
    }
    Ok(sent)
}

/// Undoes `accepted` (the commands before a refused one); the words of what it did.
async fn undo(table: &TableHandle, found: &[Before], accepted: &[Command]) -> String {
    let mut undo = Vec::new();
    for c in accepted {
        if let Command::MoveAbs { axis, .. }
        | Command::Rate { axis, .. }
        | Command::Home(AxisSel::One(axis)) = c
        {
            undo.push(Command::Stop(AxisSel::One(*axis)));
        }
        if let Command::Home(AxisSel::All) = c {
            undo.push(Command::Stop(AxisSel::All));
        }
    }
    let changed_mode = |b: &Before| {
        accepted
            .iter()
            .any(|c| matches!(c, Command::SetMode(x, m) if *x == b.axis && Some(*m) != b.mode))
    };
    let enabled = |a: Axis| {
        accepted.iter().any(|c| match c {
            Command::Enable(AxisSel::All) => true,
            Command::Enable(AxisSel::One(x)) => *x == a,
            _ => false,
        })
    };
    for b in found {
        if let Some(mode) = b.mode.filter(|_| changed_mode(b)) {
            undo.push(Command::SetMode(b.axis, mode));
        }
        if enabled(b.axis) && !b.enabled {
            undo.push(Command::Disable(AxisSel::One(b.axis)));
        }
    }
    if undo.is_empty() {
        return "nothing was changed".into();
    }
    let mut done = Vec::new();
    for c in &undo {
        match table.command(*c).await {
            Ok(_) => done.push(c.to_string()),
            Err(e) => {
                tracing::warn!(%c, error = %e, "undoing a refused manual command");
                done.push(format!("{c} (failed: {e})"));
            }
        }
    }
    format!("undone: {}", done.join(", "))
}

/// A manual command on the axes `wanted` (each left in the given mode): the axes read,
/// then `cmds` sent while no run is active (`409` otherwise), undone if refused.
async fn manual_undoing(
    state: &AppState,
    wanted: Vec<(Axis, Mode)>,
    cmds: Vec<Command>,
) -> Result<(StatusCode, Json<Accepted>), ApiError> {
    let table = state.devices.table.clone();
    require_connected(&table)?;
    let sent = state
        .runs
        .when_idle(async {
            let found = before(&table, &wanted).await?;
            send_undoing(&table, &found, &cmds).await
        })
        .await
        .map_err(|id| {
            ApiError::Conflict(format!(
                "run {id} is active: the table is the run's until it ends (POST /api/table/stop aborts it)"
            ))
        })??;
    tracing::info!(commands = ?sent, "manual table command");
    Ok((
        StatusCode::ACCEPTED,
        Json(Accepted {
            commands: sent,
            aborted_run: None,
        }),
    ))
}

// ---------------------------------------------------------------------------------
// Handlers

#[utoipa::path(post, path = "/api/table/move", request_body = MoveRequest,
    security(("bearer" = [])),
    responses((status = 202, body = Accepted), (status = 401, body = ErrorBody),
        (status = 400, description = "the body is not JSON", body = ErrorBody),
        (status = 413, description = "body too large", body = ErrorBody),
        (status = 409, description = "a run is active", body = ErrorBody),
        (status = 422, description = "bad body or refused by the controller", body = ErrorBody),
        (status = 503, description = "table disconnected", body = ErrorBody)))]
pub async fn table_move(
    State(state): State<AppState>,
    JsonBody(req): JsonBody<MoveRequest>,
) -> Result<(StatusCode, Json<Accepted>), ApiError> {
    let a = axis(req.axis)?;
    let limits = Limits::of(&state);
    limits.check_target("deg", a, req.deg)?;
    if let Some(v) = req.vel_dps {
        limits.check_speed("vel_dps", v, true)?;
    }
    manual_undoing(
        &state,
        vec![(a, Mode::Pos)],
        vec![
            Command::Enable(a.into()),
            Command::SetMode(a, Mode::Pos),
            Command::MoveAbs {
                axis: a,
                deg: req.deg,
                vel_dps: req.vel_dps,
            },
        ],
    )
    .await
}

#[utoipa::path(post, path = "/api/table/rate", request_body = RateRequest,
    security(("bearer" = [])),
    responses((status = 202, body = Accepted), (status = 401, body = ErrorBody),
        (status = 400, description = "the body is not JSON", body = ErrorBody),
        (status = 413, description = "body too large", body = ErrorBody),
        (status = 409, description = "a run is active", body = ErrorBody),
        (status = 422, description = "bad body or refused by the controller", body = ErrorBody),
        (status = 503, description = "table disconnected", body = ErrorBody)))]
pub async fn table_rate(
    State(state): State<AppState>,
    JsonBody(req): JsonBody<RateRequest>,
) -> Result<(StatusCode, Json<Accepted>), ApiError> {
    let a = axis(req.axis)?;
    let limits = Limits::of(&state);
    limits.check_speed("dps", req.dps, false)?;
    if !limits.is_continuous(a) && req.dps != 0.0 {
        return Err(ApiError::invalid(
            "axis",
            format!(
                "axis {n} has travel limits (−{LIMITED_DEG}°, {LIMITED_DEG}°]: a constant rate \
                 would drive it into them; only the continuous axis (controller axis {c}, \
                 wired as outer) spins — move axis {n} instead",
                n = a.number(),
                c = limits.continuous
            ),
        ));
    }
    if let Some(v) = req.acc_dps2 {
        finite("acc_dps2", v)?;
        if v <= 0.0 {
            return Err(ApiError::invalid(
                "acc_dps2",
                format!("acc_dps2 {v} °/s² must be positive"),
            ));
        }
    }
    manual_undoing(
        &state,
        vec![(a, Mode::Rate)],
        vec![
            Command::Enable(a.into()),
            Command::SetMode(a, Mode::Rate),
            Command::Rate {
                axis: a,
                dps: req.dps,
                acc_dps2: req.acc_dps2,
            },
        ],
    )
    .await
}

#[utoipa::path(post, path = "/api/table/stop", request_body = AxisRequest,
    security(("bearer" = [])),
    responses((status = 202, description = "stopping (and the active run aborted); any body \
        or none, any Content-Type or none: a body that is not `{\"axis\": 1..3}` stops every axis", body = Accepted),
        (status = 401, body = ErrorBody),
        (status = 503, description = "table disconnected (the active run is aborted all the same)", body = ErrorBody)))]
pub async fn table_stop(
    State(state): State<AppState>,
    body: axum::body::Body,
) -> Result<(StatusCode, Json<Accepted>), ApiError> {
    let sel = stop_selection(body, state.config.body_limit).await;
    let table = state.devices.table.clone();
    // The stop first (a controlled stop right now), then the run's own abort.
    let cmd = Command::Stop(sel);
    let sent = if table.is_connected() {
        Some(table.command(cmd).await.map_err(|e| table_error(&cmd, e)))
    } else {
        None
    };
    let active = state.runs.active_id().await;
    if let Some(id) = active {
        tracing::warn!(
            run = id,
            "POST /api/table/stop during run {id}: aborting it"
        );
        // Already ended (a race) is fine: the table is stopped either way.
        let _ = state.runs.abort(id).await;
    }
    match sent {
        Some(Ok(_)) => {}
        Some(Err(e)) => return Err(e),
        None => require_connected(&table)?,
    }
    tracing::info!(%cmd, "manual table stop");
    Ok((
        StatusCode::ACCEPTED,
        Json(Accepted {
            commands: vec![cmd.to_string()],
            aborted_run: active.map(|id| id.to_string()),
        }),
    ))
}

/// Longest wait for a STOP's body: a client that announces one and sends it slowly
/// gets every axis stopped once this has passed.
const STOP_BODY_WAIT: std::time::Duration = std::time::Duration::from_millis(500);

/// What a STOP stops: the one axis of a body that is exactly `{"axis": 1..3}`; every
/// axis for anything else (no body, `{}`, `null`, `[]`, text, a form, a body too large
/// or too slow): the safe reading, never a refusal that stops nothing.
async fn stop_selection(body: axum::body::Body, limit: usize) -> AxisSel {
    use axum::body::HttpBody;
    if body.is_end_stream() {
        return AxisSel::All;
    }
    let bytes = match tokio::time::timeout(STOP_BODY_WAIT, axum::body::to_bytes(body, limit)).await
    {
        Ok(Ok(b)) => b,
        Ok(Err(e)) => {
            tracing::warn!(error = %e, "STOP: unreadable body: stopping every axis");
            return AxisSel::All;
        }
        Err(_) => {
            tracing::warn!(
                "STOP: body not received within {STOP_BODY_WAIT:?}: stopping every axis"
            );
            return AxisSel::All;
        }
    };
    let sel = single_axis(&bytes).map_or(AxisSel::All, AxisSel::One);
    if sel == AxisSel::All && !bytes.iter().all(u8::is_ascii_whitespace) && bytes.as_ref() != b"{}"
    {
        tracing::info!("STOP: the body names no single axis: stopping every axis");
    }
    sel
}

/// The axis of a STOP body that is exactly `{"axis": n}` with n in 1..3.
fn single_axis(bytes: &[u8]) -> Option<Axis> {
    let serde_json::Value::Object(m) = serde_json::from_slice(bytes).ok()? else {
        return None;
    };
    if m.len() != 1 {
        return None;
    }
    let n = m.get("axis")?.as_u64()?;
    Axis::from_number(u8::try_from(n).ok()?)
}

#[utoipa::path(post, path = "/api/table/home", request_body = AxisRequest,
    security(("bearer" = [])),
    responses((status = 202, body = Accepted), (status = 401, body = ErrorBody),
        (status = 400, description = "the body is not JSON", body = ErrorBody),
        (status = 413, description = "body too large", body = ErrorBody),
        (status = 409, description = "a run is active", body = ErrorBody),
        (status = 422, description = "bad body or refused by the controller", body = ErrorBody),
        (status = 503, description = "table disconnected", body = ErrorBody)))]
pub async fn table_home(
    State(state): State<AppState>,
    JsonBody(req): JsonBody<AxisRequest>,
) -> Result<(StatusCode, Json<Accepted>), ApiError> {
    let sel = axis_sel(req.axis)?;
    // HOME puts the axis in position mode and moves it: like a move, undone if refused.
    let wanted = sel.axes().into_iter().map(|a| (a, Mode::Pos)).collect();
    manual_undoing(
        &state,
        wanted,
        vec![Command::Enable(sel), Command::Home(sel)],
    )
    .await
}

#[utoipa::path(post, path = "/api/table/park", request_body = ParkRequest,
    security(("bearer" = [])),
    responses((status = 202, body = Accepted), (status = 401, body = ErrorBody),
        (status = 400, description = "the body is not JSON", body = ErrorBody),
        (status = 413, description = "body too large", body = ErrorBody),
        (status = 409, description = "a run is active", body = ErrorBody),
        (status = 422, description = "bad body or refused by the controller", body = ErrorBody),
        (status = 503, description = "table disconnected", body = ErrorBody)))]
pub async fn table_park(
    State(state): State<AppState>,
    JsonBody(_req): JsonBody<ParkRequest>,
) -> Result<(StatusCode, Json<Accepted>), ApiError> {
    let park = state.config.park_deg.0;
    let vel = state.config.move_dps;
    let limits = Limits::of(&state);
    for a in Axis::ALL {
        limits
            .check_target("park_deg", a, park[a.index()])
            .map_err(|e| match e {
                ApiError::Invalid { message, .. } => ApiError::Invalid {
                    field: None,
                    message: format!("--park-deg: {message}"),
                },
                other => other,
            })?;
    }
    let mut cmds = vec![Command::Enable(AxisSel::All)];
    for a in Axis::ALL {
        cmds.push(Command::SetMode(a, Mode::Pos));
    }
    for a in Axis::ALL {
        cmds.push(Command::MoveAbs {
            axis: a,
            deg: park[a.index()],
            vel_dps: Some(vel),
        });
    }
    let wanted = Axis::ALL.iter().map(|&a| (a, Mode::Pos)).collect();
    manual_undoing(&state, wanted, cmds).await
}

#[utoipa::path(post, path = "/api/table/clear",
    security(("bearer" = [])),
    responses((status = 202, body = Accepted), (status = 401, body = ErrorBody),
        (status = 409, description = "a run is active", body = ErrorBody),
        (status = 503, description = "table disconnected", body = ErrorBody)))]
pub async fn table_clear(
    State(state): State<AppState>,
) -> Result<(StatusCode, Json<Accepted>), ApiError> {
    manual(&state, vec![Command::Clear]).await
}

/// The manual-control routes' part of the OpenAPI document (merged into
/// [`crate::openapi::ApiDoc`]'s).
#[derive(utoipa::OpenApi)]
#[openapi(
    paths(
        table_move,
        table_rate,
        table_stop,
        table_home,
        table_park,
        table_clear
    ),
    components(schemas(MoveRequest, RateRequest, AxisRequest, ParkRequest, Accepted))
)]
pub struct TableApiDoc;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stop_body_names_one_axis_or_stops_them_all() {
        assert_eq!(single_axis(br#"{"axis": 2}"#), Axis::from_number(2));
        for all in [
            &b""[..],
            b"{}",
            b"null",
            b"[]",
            b"[1]",
            b"1",
            b"garbage",
            b"axis=1",
            br#"{"axis": 0}"#,
            br#"{"axis": 4}"#,
            br#"{"axis": 1.5}"#,
            br#"{"axis": "1"}"#,
            br#"{"axis": null}"#,
            br#"{"axis": 1, "also": 2}"#,
        ] {
            assert_eq!(single_axis(all), None, "{}", String::from_utf8_lossy(all));
        }
    }
}
