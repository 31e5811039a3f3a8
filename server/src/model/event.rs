//! The kinds of a run's log entries (`events.kind`, `GET /api/runs/{id}/log`).

use serde::{Deserialize, Serialize};

/// What a log entry is about. The spellings are those the station has always written;
/// a kind this version does not know (a newer station's) reads as [`EventKind::Other`]
/// and is shown as stored.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum EventKind {
    /// The run's task started.
    Start,
    /// The run stopped (ended, aborted, failed).
    Stop,
    /// Something the table did or was told (cleared, homed, stopped, a manual command).
    Table,
    /// A plan position reached.
    Position,
    /// The warm-up before the first step.
    WarmUp,
    /// The result was computed.
    Solved,
    /// The operator accepted a rank-deficient plan.
    Unobservable,
    /// The run was resumed.
    Resume,
    /// A spelling this version does not know.
    Other(String),
}

impl EventKind {
    pub fn as_str(&self) -> &str {
        match self {
            EventKind::Start => "start",
            EventKind::Stop => "stop",
            EventKind::Table => "table",
            EventKind::Position => "position",
            EventKind::WarmUp => "warm-up",
            EventKind::Solved => "solved",
            EventKind::Unobservable => "unobservable",
            EventKind::Resume => "resume",
            EventKind::Other(s) => s,
        }
    }

    pub fn parse(s: &str) -> EventKind {
        match s {
            "start" => EventKind::Start,
            "stop" => EventKind::Stop,
            "table" => EventKind::Table,
            "position" => EventKind::Position,
            "warm-up" => EventKind::WarmUp,
            "solved" => EventKind::Solved,
            "unobservable" => EventKind::Unobservable,
            "resume" => EventKind::Resume,
            other => EventKind::Other(other.to_string()),
        }
    }
}

impl std::fmt::Display for EventKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl From<String> for EventKind {
    fn from(s: String) -> Self {
        EventKind::parse(&s)
    }
}

impl Serialize for EventKind {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.as_str())
    }
}

impl<'de> Deserialize<'de> for EventKind {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        Ok(EventKind::parse(&String::deserialize(d)?))
    }
}

impl utoipa::PartialSchema for EventKind {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        utoipa::openapi::schema::ObjectBuilder::new()
            .schema_type(utoipa::openapi::schema::Type::String)
            .description(Some(
                "start, stop, table, position, warm-up, solved, unobservable or resume",
            ))
            .into()
    }
}

impl utoipa::ToSchema for EventKind {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_kind_keeps_its_stored_spelling() {
        for k in [
            "start",
            "stop",
            "table",
            "position",
            "warm-up",
            "solved",
            "unobservable",
            "resume",
        ] {
            let kind = EventKind::parse(k);
            assert!(!matches!(kind, EventKind::Other(_)), "{k}");
            assert_eq!(kind.as_str(), k);
            assert_eq!(serde_json::to_value(&kind).unwrap(), k);
        }
        assert_eq!(
            EventKind::parse("calibrated"),
            EventKind::Other("calibrated".into())
        );
    }
}
