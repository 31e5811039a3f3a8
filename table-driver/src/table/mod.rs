//! The three-axis table controller (`shared/spec/table-protocol.md`): the line codec
//! with typed commands and replies ([`codec`]) and a client task with a cloneable
//! handle ([`client`]).

pub mod acl;
pub mod client;
pub mod codec;
pub mod dialect;
pub mod wiring;

pub use client::{
    AxisSnapshot, ClientConfig, Identity, LineIo, OpenFuture, TableError, TableHandle,
    TableSnapshot, spawn, spawn_dialect, spawn_reconnecting, spawn_reconnecting_async, spawn_with,
};
pub use codec::{Axis, AxisSel, Command, ErrorCode, Mode, Reply, Status};
pub use dialect::Dialect;
pub use wiring::{AxisWiring, Wiring, WiringError};
