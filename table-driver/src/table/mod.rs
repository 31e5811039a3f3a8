//! The three-axis table controller: protocol codec, typed commands/replies, client.
