//! The table client: one task owns the line (`Framed<T, ClientCodec>`), callers hold a
//! cloneable [`TableHandle`] that sends each command with a oneshot for its reply.
//!
//! - Every request has a reply timeout ([`ClientConfig::reply_timeout`]).
//! - A disconnect (EOF, EIO of a closed pty, any read/write error) ends the task: every
//!   pending and later call returns [`TableError::Disconnected`] at once.
//! - After any `!`/`#` reply the task drains the `ERR?` FIFO (until `%0,NO ERROR`, at most
//!   10 entries) and logs what it held.
//! - Waits ([`TableHandle::move_to`], [`TableHandle::spin`], [`TableHandle::home`]) poll
//!   `STAT?` and read back the position or rate the command asked for, so the "in
//!   position" or "at rate" the controller may still show for the previous command just
//!   after a new one is never taken for this one's (no fixed wait after the command).
//!   Every wait has a wall-clock timeout; on a timeout or a latched fault it issues
//!   `STOP ALL` (`ABORT` if that fails) before returning the typed error.
//! - Every `POS?`/`VEL?`/`STAT?`/`MODE?`/`*IDN?` answer updates a [`TableSnapshot`]
//!   (`watch`), read cheaply with [`TableHandle::snapshot`].
//!
//! - [`spawn_reconnecting`] owns the opening of the line too: it retries a device that
//!   is absent or unopenable (and one whose link dropped) every `retry` period, so a
//!   replugged adapter reconnects on its own; meanwhile every call is `Disconnected` and
//!   the snapshot says why (`last_error`). A [`TableHandle::pinned`] handle only ever
//!   talks to the connection current when it was made (a run must not carry on, unaware,
//!   on a table that was unplugged and replugged under it).
//!
//! The protocol has no request ids: after a reply timeout the next command waits until
//! the line has been quiet for 250 ms (at most one reply timeout), discarding and logging
//! any late reply, so that a reply up to 250 ms late never answers the wrong command.
//!
//! Before every command the task also discards whatever the line delivered unasked
//! (complete lines, and a fragment of line noise without its terminator), so stale
//! input never prefixes the reply to the next command (a run's first one included).

use std::fmt;
use std::sync::Arc;
use std::time::Duration;

use futures::{SinkExt, StreamExt};
use tokio::io::{AsyncRead, AsyncWrite};
use tokio::sync::{mpsc, oneshot, watch};
use tokio::task::JoinHandle;
use tokio::time::Instant;
use tokio_util::codec::Framed;

use super::acl;
use super::codec::{Axis, AxisSel, ClientCodec, Command, ErrorCode, MAX_LINE, Mode, Reply, Status};
use super::dialect::{AclLink, Dialect, WireCodec, WireItem, WireOut};

/// What a table operation can fail with.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TableError {
    /// `!<code>,<text>`: the controller refused the command; nothing changed.
    #[error("table rejected the command: !{code},{text}")]
    Rejected { code: u16, text: String },
    /// `#<code>,<text>` or a fault bit seen while waiting: a latched fault or interlock.
    #[error("table fault: #{code},{text}")]
    Fault { code: u16, text: String },
    /// No reply, or the awaited state was not reached, within `after`.
    #[error("table timeout: {what} not done within {after:?}")]
    Timeout { what: String, after: Duration },
    /// The line is gone (EOF, EIO, write error) or the client task has ended.
    #[error("table disconnected")]
    Disconnected,
    /// The controller answered something the protocol does not allow.
    #[error("table protocol error: {0}")]
    Protocol(String),
    /// The caller's arguments cannot be sent (not finite, line too long).
    #[error("invalid table command: {0}")]
    InvalidArgument(String),
}

/// Client settings.
#[derive(Debug, Clone)]
pub struct ClientConfig {
    /// How long to wait for each reply line.
    pub reply_timeout: Duration,
    /// `STAT?` polling period of the waits.
    pub poll_period: Duration,
    /// Requests queued to the client task.
    pub queue: usize,
}

impl Default for ClientConfig {
    fn default() -> Self {
        Self {
            reply_timeout: Duration::from_secs(2),
            poll_period: Duration::from_millis(20),
            queue: 32,
        }
    }
}

/// `*IDN?` answer: `<maker>,<model>,<serial>,<firmware>`.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Identity {
    pub maker: String,
    pub model: String,
    pub serial: String,
    pub firmware: String,
}

impl fmt::Display for Identity {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{},{},{},{}",
            self.maker, self.model, self.serial, self.firmware
        )
    }
}

impl Identity {
    pub fn parse(data: &str) -> Result<Identity, TableError> {
        let parts: Vec<&str> = data.split(',').collect();
        match parts[..] {
            [maker, model, serial, firmware] => Ok(Identity {
                maker: maker.into(),
                model: model.into(),
                serial: serial.into(),
                firmware: firmware.into(),
            }),
            _ => Err(TableError::Protocol(format!(
                "*IDN? answer {data:?} is not <maker>,<model>,<serial>,<firmware>"
            ))),
        }
    }
}

/// The last values the client saw for one axis (`None` until first read).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct AxisSnapshot {
    pub angle_deg: Option<f64>,
    pub rate_dps: Option<f64>,
    pub status: Option<Status>,
    pub mode: Option<Mode>,
}

/// The client's view of the table, updated from every answer it reads.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct TableSnapshot {
    pub connected: bool,
    pub identity: Option<Identity>,
    /// Axes 1, 2, 3.
    pub axes: [AxisSnapshot; 3],
    /// The last `!`/`#` reply or failed wait, as text.
    pub last_error: Option<String>,
    /// The last fault (`#` reply or `#` entry of the error FIFO) since `CLR`.
    pub last_fault: Option<(u16, String)>,
    /// Number of the current connection (1 for the first; counts reconnections).
    pub link: u64,
    /// Which command language the controller speaks.
    pub dialect: Dialect,
    /// Acutrol3000: each axis's interlock as last read (`None` until read, and always
    /// for the station's own protocol).
    pub interlocks: [Option<acl::Interlock>; 3],
    /// Acutrol3000: each axis's factory ceilings (`:LIM:ABS?`), read at connect.
    pub limits: [Option<acl::AxisLimits>; 3],
}

impl Default for TableSnapshot {
    fn default() -> Self {
        Self {
            connected: true,
            identity: None,
            axes: Default::default(),
            last_error: None,
            last_fault: None,
            link: 1,
            dialect: Dialect::Station,
            interlocks: [None; 3],
            limits: [None; 3],
        }
    }
}

struct Request {
    cmd: Command,
    /// Only for this connection (see [`TableHandle::pinned`]).
    pin: Option<u64>,
    reply: oneshot::Sender<Result<Reply, TableError>>,
}

/// Cloneable handle to the client task.
#[derive(Clone)]
pub struct TableHandle {
    tx: mpsc::Sender<Request>,
    cfg: Arc<ClientConfig>,
    snapshot: Arc<watch::Sender<TableSnapshot>>,
    pin: Option<u64>,
    dialect: Dialect,
}

impl fmt::Debug for TableHandle {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("TableHandle")
            .field("cfg", &self.cfg)
            .finish_non_exhaustive()
    }
}

/// Starts the client task on `io` with default settings.
pub fn spawn<T>(io: T) -> (TableHandle, JoinHandle<()>)
where
    T: AsyncRead + AsyncWrite + Unpin + Send + 'static,
{
    spawn_with(io, ClientConfig::default())
}

/// Starts the client task on `io`. The task ends when the line disconnects or every
/// handle is dropped.
pub fn spawn_with<T>(io: T, cfg: ClientConfig) -> (TableHandle, JoinHandle<()>)
where
    T: AsyncRead + AsyncWrite + Unpin + Send + 'static,
{
    spawn_dialect(io, cfg, Dialect::Station)
}

/// Starts the client task on `io`, speaking `dialect` to the controller.
pub fn spawn_dialect<T>(io: T, cfg: ClientConfig, dialect: Dialect) -> (TableHandle, JoinHandle<()>)
where
    T: AsyncRead + AsyncWrite + Unpin + Send + 'static,
{
    let (tx, rx) = mpsc::channel(cfg.queue.max(1));
    let snap_tx = Arc::new(watch::Sender::new(TableSnapshot {
        dialect,
        ..TableSnapshot::default()
    }));
    let cfg = Arc::new(cfg);
    let task = ClientTask::new(io, cfg.clone(), snap_tx.clone(), 1, dialect);
    let join = tokio::spawn(task.run(rx));
    (
        TableHandle {
            tx,
            cfg,
            snapshot: snap_tx,
            pin: None,
            dialect,
        },
        join,
    )
}

/// A table line of any kind (serial port, pty, duplex), boxed.
pub trait LineIo: AsyncRead + AsyncWrite + Unpin + Send + 'static {}
impl<T: AsyncRead + AsyncWrite + Unpin + Send + 'static> LineIo for T {}

/// Starts a client task that opens the line itself with `open` (its error text is shown
/// as the snapshot's `last_error`), identifies the controller (`*IDN?`), and, whenever
/// opening or identifying fails or the line drops, tries again after `retry`. The task
/// ends when every handle is dropped.
pub fn spawn_reconnecting<F>(
    mut open: F,
    cfg: ClientConfig,
    retry: Duration,
) -> (TableHandle, JoinHandle<()>)
where
    F: FnMut() -> Result<Box<dyn LineIo>, String> + Send + 'static,
{
    spawn_reconnecting_async(
        move || {
            let r = open();
            Box::pin(async move { r })
        },
        cfg,
        retry,
        Dialect::Station,
    )
}

/// What [`spawn_reconnecting_async`] opens a line with (a TCP connect is async).
pub type OpenFuture =
    std::pin::Pin<Box<dyn std::future::Future<Output = Result<Box<dyn LineIo>, String>> + Send>>;

/// [`spawn_reconnecting`] with an async opener and a dialect: for `tcp:HOST:PORT`
/// (a controller that goes away is tried again like a serial device) and for the
/// Acutrol3000 (which is identified and set up on every new connection, its
/// interlocks opened).
pub fn spawn_reconnecting_async<F>(
    open: F,
    cfg: ClientConfig,
    retry: Duration,
    dialect: Dialect,
) -> (TableHandle, JoinHandle<()>)
where
    F: FnMut() -> OpenFuture + Send + 'static,
{
    let (tx, rx) = mpsc::channel(cfg.queue.max(1));
    let snap_tx = Arc::new(watch::Sender::new(TableSnapshot {
        connected: false,
        link: 0,
        last_error: Some("not opened yet".into()),
        dialect,
        ..TableSnapshot::default()
    }));
    let cfg = Arc::new(cfg);
    let join = tokio::spawn(supervise(
        open,
        cfg.clone(),
        snap_tx.clone(),
        rx,
        retry,
        dialect,
    ));
    (
        TableHandle {
            tx,
            cfg,
            snapshot: snap_tx,
            pin: None,
            dialect,
        },
        join,
    )
}

async fn supervise<F>(
    mut open: F,
    cfg: Arc<ClientConfig>,
    snapshot: Arc<watch::Sender<TableSnapshot>>,
    mut rx: mpsc::Receiver<Request>,
    retry: Duration,
    dialect: Dialect,
) where
    F: FnMut() -> OpenFuture + Send + 'static,
{
    let mut link = 0u64;
    let mut last_logged: Option<String> = None;
    loop {
        let why = match open().await {
            Err(reason) => reason,
            Ok(io) => {
                link += 1;
                let mut task = ClientTask::new(io, cfg.clone(), snapshot.clone(), link, dialect);
                // A line just opened may still carry replies meant for an earlier
                // client (one killed mid-command): wait for quiet, discarding them,
                // before the first command, so no reply answers the wrong one.
                task.desynced = true;
                match task.exchange(Command::Identify).await {
                    Ok(Reply::Ok(data)) if Identity::parse(&data).is_err() => {
                        // A stale reply taken for the identity: the replies are not
                        // ours yet; try again.
                        format!("the controller answered {data:?} to *IDN?")
                    }
                    Ok(Reply::Ok(data)) => {
                        let identity = Identity::parse(&data).ok();
                        tracing::info!(idn = %data, link, "table controller connected");
                        last_logged = None;
                        snapshot.send_modify(|s| {
                            s.connected = true;
                            s.link = link;
                            s.identity = identity;
                            s.last_error = None;
                        });
                        match task.serve(&mut rx).await {
                            Served::HandlesGone => return,
                            Served::Disconnected(why) => why,
                        }
                    }
                    Ok(other) => format!("the controller answered {other} to *IDN?"),
                    Err(e) => format!("no usable answer to *IDN?: {e}"),
                }
            }
        };
        if last_logged.as_deref() != Some(why.as_str()) {
            tracing::warn!("table controller not connected: {why} (retrying every {retry:?})");
            last_logged = Some(why.clone());
        }
        snapshot.send_modify(|s| {
            s.connected = false;
            s.last_error = Some(why.clone());
        });
        let until = Instant::now() + retry;
        loop {
            tokio::select! {
                req = rx.recv() => match req {
                    None => return,
                    Some(r) => { let _ = r.reply.send(Err(TableError::Disconnected)); }
                },
                _ = tokio::time::sleep_until(until) => break,
            }
        }
    }
}

/// How [`ClientTask::serve`] ended.
enum Served {
    HandlesGone,
    Disconnected(String),
}

/// The line is dead.
struct Gone;

pub(super) struct ClientTask<T> {
    pub(super) framed: Framed<T, WireCodec>,
    pub(super) cfg: Arc<ClientConfig>,
    pub(super) snapshot: Arc<watch::Sender<TableSnapshot>>,
    /// A reply timed out: a late one may still arrive and must not answer the next.
    desynced: bool,
    /// Number of this connection ([`TableSnapshot::link`]).
    link: u64,
    /// Why the line went away, once it has.
    gone: Option<String>,
    /// The Acutrol3000 link's state (`None`: the station's own protocol).
    pub(super) acl: Option<AclLink>,
}

/// Quiet time that ends the discarding of late replies after a reply timeout (at most
/// the reply timeout; the whole resync is bounded by the reply timeout too).
const RESYNC_QUIET: Duration = Duration::from_millis(250);

impl<T> ClientTask<T>
where
    T: AsyncRead + AsyncWrite + Unpin + Send + 'static,
{
    fn new(
        io: T,
        cfg: Arc<ClientConfig>,
        snapshot: Arc<watch::Sender<TableSnapshot>>,
        link: u64,
        dialect: Dialect,
    ) -> Self {
        let (codec, acl) = match dialect {
            Dialect::Station => (WireCodec::Station(ClientCodec::new()), None),
            Dialect::Acutrol3000 { framing } => (
                WireCodec::Acl(acl::ClientCodec::new(framing)),
                Some(AclLink::new(framing)),
            ),
        };
        Self {
            framed: Framed::new(io, codec),
            cfg,
            snapshot,
            desynced: false,
            link,
            gone: None,
            acl,
        }
    }

    async fn run(mut self, mut rx: mpsc::Receiver<Request>) {
        let why = match self.serve(&mut rx).await {
            Served::HandlesGone => return,
            Served::Disconnected(why) => why,
        };
        self.snapshot.send_modify(|s| {
            s.connected = false;
            s.last_error = Some(why);
        });
        rx.close();
        while let Ok(req) = rx.try_recv() {
            let _ = req.reply.send(Err(TableError::Disconnected));
        }
    }

    /// Answers requests on this line until it goes away or every handle is dropped.
    async fn serve(&mut self, rx: &mut mpsc::Receiver<Request>) -> Served {
        loop {
            tokio::select! {
                req = rx.recv() => {
                    let Some(req) = req else {
                        tracing::debug!("table client: all handles dropped");
                        return Served::HandlesGone;
                    };
                    if req.pin.is_some_and(|p| p != self.link) {
                        let _ = req.reply.send(Err(TableError::Disconnected));
                        continue;
                    }
                    let result = self.exchange(req.cmd).await;
                    let gone = matches!(result, Err(TableError::Disconnected));
                    let failed = matches!(result, Ok(Reply::Rejected { .. } | Reply::Fault { .. }));
                    if let Ok(reply) = &result {
                        self.observe(&req.cmd, reply);
                    }
                    let _ = req.reply.send(result);
                    // (ACL drains the controller's queue itself, inside the exchange.)
                    if gone || (failed && self.acl.is_none() && self.drain_errors().await.is_err()) {
                        break;
                    }
                }
                item = self.framed.next() => match item {
                    Some(Ok(line)) => {
                        tracing::warn!(?line, "table client: discarding unsolicited or late reply");
                    }
                    Some(Err(e)) => {
                        tracing::warn!(error = %e, "table line read error: disconnected");
                        self.gone = Some(format!("link lost: read error: {e}"));
                        break;
                    }
                    None => {
                        tracing::warn!("table line closed (EOF): disconnected");
                        break;
                    }
                },
            }
        }
        Served::Disconnected(
            self.gone
                .take()
                .unwrap_or_else(|| "link lost: the line closed (EOF)".into()),
        )
    }

    /// Sends one command and reads its reply (in the dialect of the line).
    async fn exchange(&mut self, cmd: Command) -> Result<Reply, TableError> {
        if self.acl.is_some() {
            return self.acl_exchange(cmd).await;
        }
        match self
            .transact(WireOut::Station(cmd), &cmd.to_string())
            .await?
        {
            WireItem::Station(Ok(reply)) => {
                tracing::trace!(%cmd, %reply, "table");
                Ok(reply)
            }
            WireItem::Station(Err(e)) => Err(TableError::Protocol(format!("reply to {cmd}: {e}"))),
            WireItem::Acl(other) => Err(TableError::Protocol(format!(
                "reply to {cmd}: {other:?} is not of the station's protocol"
            ))),
        }
    }

    /// Sends one message and reads one reply item, with the reply timeout, the resync
    /// after a timed-out reply and the discarding of stale input.
    pub(super) async fn transact(
        &mut self,
        out: WireOut,
        what: &str,
    ) -> Result<WireItem, TableError> {
        let t = self.cfg.reply_timeout;
        if self.desynced {
            // Discard late replies until the line has been quiet for a moment.
            let quiet = RESYNC_QUIET.min(t);
            let give_up = tokio::time::Instant::now() + t;
            loop {
                if tokio::time::Instant::now() >= give_up {
                    tracing::warn!("table client: line never went quiet; sending anyway");
                    break;
                }
                match tokio::time::timeout(quiet, self.framed.next()).await {
                    Err(_) => break,
                    Ok(Some(Ok(line))) => {
                        tracing::warn!(?line, "table client: discarding a late reply");
                    }
                    Ok(Some(Err(e))) => {
                        tracing::warn!(error = %e, "table line read error: disconnected");
                        self.gone = Some(format!("link lost: read error: {e}"));
                        return Err(TableError::Disconnected);
                    }
                    Ok(None) => {
                        tracing::warn!("table line closed (EOF): disconnected");
                        return Err(TableError::Disconnected);
                    }
                }
            }
            self.desynced = false;
        }
        self.drain_stale()?;
        match tokio::time::timeout(t, self.framed.send(out)).await {
            Ok(Ok(())) => {}
            Ok(Err(e)) => {
                tracing::warn!(error = %e, cmd = what, "table line write error: disconnected");
                self.gone = Some(format!("link lost: write error: {e}"));
                return Err(TableError::Disconnected);
            }
            Err(_) => {
                return Err(TableError::Timeout {
                    what: format!("sending {what}"),
                    after: t,
                });
            }
        }
        match tokio::time::timeout(t, self.framed.next()).await {
            Ok(Some(Ok(item))) => Ok(item),
            Ok(Some(Err(e))) => {
                tracing::warn!(error = %e, cmd = what, "table line read error: disconnected");
                self.gone = Some(format!("link lost: read error: {e}"));
                Err(TableError::Disconnected)
            }
            Ok(None) => {
                tracing::warn!(cmd = what, "table line closed (EOF): disconnected");
                Err(TableError::Disconnected)
            }
            Err(_) => {
                tracing::warn!(cmd = what, ?t, "table: no reply");
                self.desynced = true;
                Err(TableError::Timeout {
                    what: format!("reply to {what}"),
                    after: t,
                })
            }
        }
    }

    /// Discards the input that is already there before a command is sent: complete
    /// lines nobody asked for and a partial line (noise without a terminator).
    fn drain_stale(&mut self) -> Result<(), TableError> {
        use futures::FutureExt;
        for _ in 0..1024 {
            match self.framed.next().now_or_never() {
                None => break,
                Some(Some(Ok(line))) => {
                    tracing::warn!(?line, "table client: discarding unsolicited input");
                }
                Some(Some(Err(e))) => {
                    tracing::warn!(error = %e, "table line read error: disconnected");
                    return Err(TableError::Disconnected);
                }
                Some(None) => {
                    tracing::warn!("table line closed (EOF): disconnected");
                    return Err(TableError::Disconnected);
                }
            }
        }
        let buf = self.framed.read_buffer_mut();
        if !buf.is_empty() {
            tracing::warn!(
                bytes = buf.len(),
                text = %String::from_utf8_lossy(buf).escape_debug(),
                "table client: discarding a partial line (line noise) before a command"
            );
            buf.clear();
        }
        self.framed.codec_mut().reset();
        Ok(())
    }

    /// Pops the `ERR?` FIFO until empty (at most 10 entries) and logs it.
    async fn drain_errors(&mut self) -> Result<(), Gone> {
        for _ in 0..10 {
            match self.exchange(Command::QueryError).await {
                Ok(Reply::Ok(d)) if d.starts_with("0,") || d == "0" => return Ok(()),
                Ok(Reply::Ok(d)) => {
                    tracing::warn!(entry = %d, "table error FIFO");
                    if let Some(f) = parse_fault_entry(&d) {
                        self.snapshot.send_modify(|s| s.last_fault = Some(f));
                    }
                }
                Ok(other) => {
                    tracing::warn!(reply = %other, "table: ERR? itself failed");
                    return Ok(());
                }
                Err(TableError::Disconnected) => return Err(Gone),
                Err(e) => {
                    tracing::warn!(error = %e, "table: ERR? drain stopped");
                    return Ok(());
                }
            }
        }
        Ok(())
    }

    fn observe(&self, cmd: &Command, reply: &Reply) {
        let data = match reply {
            Reply::Ok(d) => d,
            other => {
                let text = other.to_string();
                let fault = match other {
                    Reply::Fault { code, text } => Some((*code, text.clone())),
                    _ => None,
                };
                self.snapshot.send_modify(|s| {
                    s.last_error = Some(format!("{cmd}: {text}"));
                    if fault.is_some() {
                        s.last_fault = fault;
                    }
                });
                return;
            }
        };
        self.snapshot.send_modify(|s| match cmd {
            Command::Identify => s.identity = Identity::parse(data).ok(),
            Command::QueryPosition(a) => s.axes[a.index()].angle_deg = data.parse().ok(),
            Command::QueryVelocity(a) => s.axes[a.index()].rate_dps = data.parse().ok(),
            Command::QueryStatus(a) => s.axes[a.index()].status = Status::parse(data),
            Command::QueryMode(a) => {
                s.axes[a.index()].mode = match data.as_str() {
                    "POS" => Some(Mode::Pos),
                    "RATE" => Some(Mode::Rate),
                    _ => None,
                }
            }
            Command::SetMode(a, m) => s.axes[a.index()].mode = Some(*m),
            Command::Clear => {
                s.last_error = None;
                s.last_fault = None;
            }
            _ => {}
        });
    }
}

/// `<code>,<text>` of an `ERR?` entry, if it is a fault (code ≥ 20).
/// A wait's read-back: `POS?` within [`ARRIVED_TOL_DEG`] of this angle (wrap-aware: the
/// continuous axis reads [0, 360)), or `VEL?` within [`AT_RATE_TOL_DPS`] of this rate.
#[derive(Debug, Clone, Copy)]
enum ReadBack {
    Position(f64),
    Rate(f64),
}

/// How close `POS?` must read to a move's target for the wait to take the controller's
/// "in position" as this move's, deg: ten times the controller's own window (0.001°,
/// `table-protocol.md`), so readout jitter never holds a settled axis. (A move shorter
/// than this cannot be told from the previous one's state: its wait ends at the first
/// "in position", with the axis within this of the target.)
pub const ARRIVED_TOL_DEG: f64 = 0.01;
/// As [`ARRIVED_TOL_DEG`] for `VEL?` against a spin's commanded rate, deg/s.
pub const AT_RATE_TOL_DPS: f64 = 0.01;

impl ReadBack {
    async fn read(self, table: &TableHandle, axis: Axis) -> Result<f64, TableError> {
        match self {
            ReadBack::Position(_) => table.position(axis).await,
            ReadBack::Rate(_) => table.rate(axis).await,
        }
    }

    fn shows(self, v: f64) -> bool {
        match self {
            ReadBack::Position(target) => {
                let d = (v - target + 180.0).rem_euclid(360.0) - 180.0;
                d.abs() < ARRIVED_TOL_DEG
            }
            ReadBack::Rate(dps) => (v - dps).abs() < AT_RATE_TOL_DPS,
        }
    }
}

fn parse_fault_entry(entry: &str) -> Option<(u16, String)> {
    let (code, text) = entry.split_once(',')?;
    let code: u16 = code.trim().parse().ok()?;
    (code >= 20).then(|| (code, text.to_string()))
}

fn check_finite(what: &str, v: f64) -> Result<(), TableError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(TableError::InvalidArgument(format!(
            "{what} {v} is not a finite number"
        )))
    }
}

fn parse_number(cmd: &Command, data: &str) -> Result<f64, TableError> {
    data.trim()
        .parse::<f64>()
        .ok()
        .filter(|v| v.is_finite())
        .ok_or_else(|| TableError::Protocol(format!("answer {data:?} to {cmd} is not a number")))
}

impl TableHandle {
    pub fn config(&self) -> &ClientConfig {
        &self.cfg
    }

    /// The last state the client saw (cheap; no traffic).
    pub fn snapshot(&self) -> TableSnapshot {
        self.snapshot.borrow().clone()
    }

    /// The command language of the controller.
    pub fn dialect(&self) -> Dialect {
        self.dialect
    }

    /// The station no longer needs the table servoed (a run ended, the station stops):
    /// on the Acutrol3000 every interlock is opened (`:MODE:OFF ALL;:INT:OPEN ALL`,
    /// i.e. `DISABLE ALL`); the station's own protocol keeps its axes as they are.
    pub async fn release(&self) -> Result<(), TableError> {
        if self.dialect.is_acutrol() {
            self.disable(AxisSel::All).await
        } else {
            Ok(())
        }
    }

    /// A `watch` of the snapshot, changed on every answer read.
    pub fn subscribe(&self) -> watch::Receiver<TableSnapshot> {
        self.snapshot.subscribe()
    }

    /// False while the line is disconnected (or once the task ended).
    pub fn is_connected(&self) -> bool {
        self.snapshot.borrow().connected && !self.tx.is_closed()
    }

    /// A handle bound to the current connection: once that line has dropped, its calls
    /// are `Disconnected` even after the table reconnects (a run holds one of these).
    pub fn pinned(&self) -> TableHandle {
        TableHandle {
            pin: Some(self.snapshot.borrow().link),
            ..self.clone()
        }
    }

    /// Sends one command and returns its reply line as it came (`!`/`#` included).
    pub async fn request(&self, cmd: Command) -> Result<Reply, TableError> {
        let len = cmd.to_string().len();
        if len > MAX_LINE {
            return Err(TableError::InvalidArgument(format!(
                "{cmd:?} makes a {len}-character line, limit {MAX_LINE}"
            )));
        }
        let (tx, rx) = oneshot::channel();
        self.tx
            .send(Request {
                cmd,
                pin: self.pin,
                reply: tx,
            })
            .await
            .map_err(|_| TableError::Disconnected)?;
        rx.await.unwrap_or(Err(TableError::Disconnected))
    }

    /// Sends one command; `%data` gives `data`, `!`/`#` become typed errors.
    pub async fn command(&self, cmd: Command) -> Result<String, TableError> {
        match self.request(cmd).await? {
            Reply::Ok(d) => Ok(d),
            Reply::Rejected { code, text } => Err(TableError::Rejected { code, text }),
            Reply::Fault { code, text } => Err(TableError::Fault { code, text }),
        }
    }

    /// Sends a command line given as text (parsed first, so only protocol commands go).
    pub async fn raw(&self, line: &str) -> Result<Reply, TableError> {
        let cmd = Command::parse(line.trim())
            .map_err(|e| TableError::InvalidArgument(format!("{line:?}: {e}")))?;
        self.request(cmd).await
    }

    async fn expect_empty(&self, cmd: Command) -> Result<(), TableError> {
        self.command(cmd).await.map(|_| ())
    }

    /// `*IDN?`.
    pub async fn identify(&self) -> Result<Identity, TableError> {
        Identity::parse(&self.command(Command::Identify).await?)
    }

    /// `ENABLE` (servo on).
    pub async fn enable(&self, sel: impl Into<AxisSel>) -> Result<(), TableError> {
        self.expect_empty(Command::Enable(sel.into())).await
    }

    /// `DISABLE` (servo off).
    pub async fn disable(&self, sel: impl Into<AxisSel>) -> Result<(), TableError> {
        self.expect_empty(Command::Disable(sel.into())).await
    }

    /// `MODE <ax> POS|RATE`.
    pub async fn set_mode(&self, axis: Axis, mode: Mode) -> Result<(), TableError> {
        self.expect_empty(Command::SetMode(axis, mode)).await
    }

    /// `MODE? <ax>`.
    pub async fn mode(&self, axis: Axis) -> Result<Mode, TableError> {
        let cmd = Command::QueryMode(axis);
        match self.command(cmd).await?.as_str() {
            "POS" => Ok(Mode::Pos),
            "RATE" => Ok(Mode::Rate),
            other => Err(TableError::Protocol(format!(
                "answer {other:?} to {cmd} is not POS or RATE"
            ))),
        }
    }

    /// `POS? <ax>`, degrees.
    pub async fn position(&self, axis: Axis) -> Result<f64, TableError> {
        let cmd = Command::QueryPosition(axis);
        parse_number(&cmd, &self.command(cmd).await?)
    }

    /// `VEL? <ax>`, deg/s.
    pub async fn rate(&self, axis: Axis) -> Result<f64, TableError> {
        let cmd = Command::QueryVelocity(axis);
        parse_number(&cmd, &self.command(cmd).await?)
    }

    /// `STAT? <ax>`.
    pub async fn status(&self, axis: Axis) -> Result<Status, TableError> {
        let cmd = Command::QueryStatus(axis);
        let data = self.command(cmd).await?;
        Status::parse(&data)
            .ok_or_else(|| TableError::Protocol(format!("answer {data:?} to {cmd} is not 0x<hex>")))
    }

    /// `STOP` (controlled deceleration, then hold). Does not wait.
    pub async fn stop(&self, sel: impl Into<AxisSel>) -> Result<(), TableError> {
        self.expect_empty(Command::Stop(sel.into())).await
    }

    /// `ABORT` (immediate stop of every axis).
    pub async fn abort(&self) -> Result<(), TableError> {
        self.expect_empty(Command::Abort).await
    }

    /// `CLR` (clears latched faults and the error FIFO).
    pub async fn clear(&self) -> Result<(), TableError> {
        self.expect_empty(Command::Clear).await
    }

    /// Reads position, rate and status of every axis (refreshes the snapshot).
    pub async fn refresh(&self) -> Result<TableSnapshot, TableError> {
        for a in Axis::ALL {
            self.position(a).await?;
            self.rate(a).await?;
            self.status(a).await?;
        }
        Ok(self.snapshot())
    }

    /// Pops the whole `ERR?` FIFO (at most 10 entries), oldest first.
    pub async fn errors(&self) -> Result<Vec<String>, TableError> {
        let mut out = Vec::new();
        for _ in 0..10 {
            let d = self.command(Command::QueryError).await?;
            if d.starts_with("0,") || d == "0" {
                break;
            }
            out.push(d);
        }
        Ok(out)
    }

    /// `STOP ALL`, or `ABORT` if that fails. Used before returning a wait's error.
    pub async fn safe_stop(&self) {
        match self.stop(AxisSel::All).await {
            Ok(()) => tracing::info!("table: STOP ALL after a failed wait"),
            Err(TableError::Disconnected) => {}
            Err(e) => {
                tracing::warn!(error = %e, "table: STOP ALL failed, sending ABORT");
                if let Err(e) = self.abort().await {
                    tracing::error!(error = %e, "table: ABORT failed too; the table may still move");
                }
            }
        }
    }

    /// Stops the table, then returns `err` (for a motion command's own failure).
    async fn fail<V>(&self, err: TableError) -> Result<V, TableError> {
        if !matches!(
            err,
            TableError::Rejected { .. } | TableError::Disconnected | TableError::InvalidArgument(_)
        ) {
            self.safe_stop().await;
        }
        Err(err)
    }

    /// The fault behind a fault bit: the first `#` entry of the error FIFO.
    async fn fault_from_fifo(&self, st: Status) -> TableError {
        let entries = self.errors().await.unwrap_or_default();
        for e in &entries {
            tracing::warn!(entry = %e, "table error FIFO");
        }
        // The task may already have drained the entry after a `#` reply: fall back to the
        // fault it recorded.
        let fault = entries
            .iter()
            .find_map(|e| parse_fault_entry(e))
            .or_else(|| self.snapshot().last_fault);
        let (code, text) = fault.unwrap_or_else(|| {
            if st.interlock_open() {
                (
                    ErrorCode::InterlockOpen.code(),
                    ErrorCode::InterlockOpen.text().into(),
                )
            } else if st.limit() {
                (ErrorCode::Limit.code(), ErrorCode::Limit.text().into())
            } else {
                (0, format!("FAULT BIT SET, STAT {st}"))
            }
        });
        if code != 0 {
            let f = (code, text.clone());
            self.snapshot.send_modify(|s| s.last_fault = Some(f));
        }
        TableError::Fault { code, text }
    }

    /// Polls `STAT? <axis>` until `done(status)` and the value `read_back` names shows
    /// what the command asked for (read each round after the status, which also keeps
    /// the snapshot current). Stops the table on a fault bit, an error, or at `deadline`.
    ///
    /// The read-back is what tells a fresh "in position" / "at rate" from the one the
    /// controller still reported for the previous command just after a new one.
    async fn wait_until(
        &self,
        axis: Axis,
        what: &str,
        started: Instant,
        deadline: Instant,
        read_back: Option<ReadBack>,
        done: impl Fn(Status) -> bool,
    ) -> Result<(), TableError> {
        loop {
            let st = match tokio::time::timeout_at(deadline, self.status(axis)).await {
                Ok(Ok(st)) => st,
                Ok(Err(e)) => return self.fail(e).await,
                Err(_) => break,
            };
            if st.fault() || st.interlock_open() {
                self.safe_stop().await;
                let err = self.fault_from_fifo(st).await;
                self.snapshot_error(&err);
                return Err(err);
            }
            let reflected = match read_back {
                None => true,
                Some(rb) => match tokio::time::timeout_at(deadline, rb.read(self, axis)).await {
                    Ok(Ok(v)) => rb.shows(v),
                    Ok(Err(e)) => return self.fail(e).await,
                    Err(_) => break,
                },
            };
            if done(st) && reflected {
                return Ok(());
            }
            if Instant::now() + self.cfg.poll_period >= deadline {
                break;
            }
            tokio::time::sleep(self.cfg.poll_period).await;
        }
        let err = TableError::Timeout {
            what: format!("{what} (axis {axis})"),
            after: started.elapsed(),
        };
        self.snapshot_error(&err);
        self.fail(err).await
    }

    fn snapshot_error(&self, err: &TableError) {
        tracing::warn!(error = %err, "table wait failed");
        let text = err.to_string();
        self.snapshot.send_modify(|s| s.last_error = Some(text));
    }

    /// `MOVEABS <axis> <deg> [<vel>]`, then waits until the controller reports in
    /// position. Needs the axis in position mode and enabled.
    pub async fn move_to(
        &self,
        axis: Axis,
        deg: f64,
        vel_dps: Option<f64>,
        timeout: Duration,
    ) -> Result<(), TableError> {
        check_finite("position", deg)?;
        if let Some(v) = vel_dps {
            check_finite("velocity", v)?;
        }
        let started = Instant::now();
        let deadline = started + timeout;
        if let Err(e) = self.command(Command::MoveAbs { axis, deg, vel_dps }).await {
            return self.fail(e).await;
        }
        self.wait_until(
            axis,
            "move to position",
            started,
            deadline,
            Some(ReadBack::Position(deg)),
            |s| s.in_position() && !s.moving(),
        )
        .await
    }

    /// `RATE <axis> <dps> [<acc>]`, then waits until the controller reports at rate.
    /// Needs the axis in rate mode and enabled.
    pub async fn spin(
        &self,
        axis: Axis,
        dps: f64,
        acc_dps2: Option<f64>,
        timeout: Duration,
    ) -> Result<(), TableError> {
        check_finite("rate", dps)?;
        if let Some(a) = acc_dps2 {
            check_finite("acceleration", a)?;
        }
        let started = Instant::now();
        let deadline = started + timeout;
        if let Err(e) = self
            .command(Command::Rate {
                axis,
                dps,
                acc_dps2,
            })
            .await
        {
            return self.fail(e).await;
        }
        self.wait_until(
            axis,
            "spin up to rate",
            started,
            deadline,
            Some(ReadBack::Rate(dps)),
            |s| s.at_rate() && !s.moving(),
        )
        .await
    }

    /// `HOME`, then waits until every selected axis is homed and in position.
    pub async fn home(&self, sel: impl Into<AxisSel>, timeout: Duration) -> Result<(), TableError> {
        let sel = sel.into();
        let started = Instant::now();
        let deadline = started + timeout;
        if let Err(e) = self.command(Command::Home(sel)).await {
            return self.fail(e).await;
        }
        for axis in sel.axes() {
            self.wait_until(
                axis,
                "home",
                started,
                deadline,
                Some(ReadBack::Position(0.0)),
                |s| s.homed() && s.in_position() && !s.moving(),
            )
            .await?;
        }
        Ok(())
    }

    /// `STOP`, then waits until every selected axis has stopped moving and reads
    /// (almost) zero rate.
    pub async fn stop_and_wait(
        &self,
        sel: impl Into<AxisSel>,
        timeout: Duration,
    ) -> Result<(), TableError> {
        let sel = sel.into();
        let started = Instant::now();
        let deadline = started + timeout;
        if let Err(e) = self.stop(sel).await {
            return self.fail(e).await;
        }
        for axis in sel.axes() {
            loop {
                self.wait_until(axis, "stop", started, deadline, None, |s| !s.moving())
                    .await?;
                match self.rate(axis).await {
                    Ok(r) if r.abs() < 1e-3 => break,
                    Ok(_) => {}
                    Err(e) => return self.fail(e).await,
                }
                if Instant::now() >= deadline {
                    let err = TableError::Timeout {
                        what: format!("stop (axis {axis})"),
                        after: started.elapsed(),
                    };
                    return self.fail(err).await;
                }
                tokio::time::sleep(self.cfg.poll_period).await;
            }
        }
        Ok(())
    }
}
