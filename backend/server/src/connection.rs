//! Socket options of every accepted connection, plain or TLS.

/// The kernel's send buffer per connection. Linux grows it to megabytes for a reader that
/// stalls, which would hold seconds of video before the hub's newest-frame-wins could drop any;
/// bounded, a slow viewer falls behind in frames the hub skips, not in stale frames queued.
pub const SEND_BUFFER_BYTES: usize = 256 * 1024;

/// Socket options of an accepted connection: no Nagle delay (deadman heartbeats and their
/// answers are small) and a bounded send buffer.
pub fn tune_connection(tcp: &tokio::net::TcpStream) {
    if let Err(error) = tcp.set_nodelay(true) {
        tracing::debug!(%error, "cannot set TCP_NODELAY");
    }
    if let Err(error) = socket2::SockRef::from(tcp).set_send_buffer_size(SEND_BUFFER_BYTES) {
        tracing::debug!(%error, "cannot bound the send buffer");
    }
}
