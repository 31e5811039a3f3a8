//! Transports: `serial:PATH?baud=N` via tokio-serial, or an in-process duplex.
