//! candle 0.11 looks up its thread count on every matrix product. Without `RAYON_NUM_THREADS` in
//! the environment that lookup parses /proc/cpuinfo (`num_cpus::get_physical`): about 35 µs a
//! product on this machine, for some 200 products in a `paper` prediction, all on the critical
//! path while the other core waits. The variable cannot be set safely once the program runs
//! (`std::env::set_var` is unsafe, and threads may already read the environment), so the binaries
//! re-execute themselves once, with the variable set to the count candle would pick anyway.

/// The variable candle (and rayon) read for their thread count.
pub const THREAD_COUNT_VAR: &str = "RAYON_NUM_THREADS";

/// Call first thing in `main`. If `RAYON_NUM_THREADS` is unset, replaces this process with the
/// same program, arguments and environment plus `RAYON_NUM_THREADS` = candle's default thread
/// count, and does not return. Returns `Ok(())` when the variable is already set, and the exec
/// error when the replacement failed; the program then runs on unchanged, only slower.
#[cfg(unix)]
pub fn reexec_with_thread_count() -> std::io::Result<()> {
    use std::os::unix::process::CommandExt;
    if std::env::var_os(THREAD_COUNT_VAR).is_some() {
        return Ok(());
    }
    let threads = candle_core::utils::get_num_threads();
    let mut args = std::env::args_os();
    let mut command = std::process::Command::new(std::env::current_exe()?);
    if let Some(program) = args.next() {
        command.arg0(program);
    }
    Err(command
        .args(args)
        .env(THREAD_COUNT_VAR, threads.to_string())
        .exec())
}

/// Other platforms: nothing to do (the cost above is Linux's /proc parsing).
#[cfg(not(unix))]
pub fn reexec_with_thread_count() -> std::io::Result<()> {
    Ok(())
}
