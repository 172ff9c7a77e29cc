//! The secondary interface (port 30002): a client sends a URScript program and closes; the
//! controller starts it, replacing a running one.

use std::time::Duration;

use tokio::io::AsyncReadExt as _;
use tokio::net::TcpStream;

use super::Shared;

/// Largest program the secondary interface accepts.
const MAX_PROGRAM_BYTES: usize = 1 << 20;

/// Reads one script from a connection (the sender closes when done) and starts it; a script
/// outside the emulator's URScript subset is refused with its error logged, as the controller
/// refuses a program that does not compile.
pub(super) async fn receive_program(mut stream: TcpStream, shared: &Shared) {
    let mut text = Vec::new();
    let read = tokio::time::timeout(
        Duration::from_secs(5),
        (&mut stream)
            .take(MAX_PROGRAM_BYTES as u64)
            .read_to_end(&mut text),
    )
    .await;
    let (Ok(Ok(_)), Ok(program)) = (read, std::str::from_utf8(&text)) else {
        tracing::warn!(
            bytes = text.len(),
            "secondary interface: unreadable script, ignored"
        );
        return;
    };
    match shared.controller().load_program(program) {
        Ok(()) => tracing::info!(bytes = text.len(), "program received and started"),
        Err(error) => tracing::warn!(%error, "secondary interface: program refused"),
    }
}
