//! `wheatd`: the command-line edge of wheat3dgs — parses the command line, sets up logging and
//! maps errors to exit codes; each command is a file of [`cli`].
//!
//! Exit codes (DESIGN.md §5): 0 ok, 1 runtime failure, 2 bad usage or bad config. Errors print as
//! one line (`{:#}` of the anyhow chain), never a panic or a backtrace.

use std::process::ExitCode;

use clap::Parser;

mod cli;

fn main() -> ExitCode {
    let args = cli::Cli::parse();
    if !args.is_daemon() {
        default_sigpipe();
    }
    tracing_subscriber::fmt()
        .with_env_filter(cli::log_filter(&args))
        .with_writer(std::io::stderr)
        .with_ansi(cli::stderr_colour())
        .init();
    tracing::debug!(version = env!("CARGO_PKG_VERSION"), "wheatd");
    match cli::run(args) {
        Ok(code) => code,
        Err(e) => {
            // One line whatever a cause's message holds (some decoders end theirs in '\n').
            let line = format!("{e:#}").split_whitespace().collect::<Vec<_>>().join(" ");
            eprintln!("error: {line}");
            if e.downcast_ref::<cli::UsageError>().is_some() {
                ExitCode::from(2)
            } else {
                ExitCode::from(1)
            }
        }
    }
}

/// A one-shot command whose stdout is closed (`wheatd check-config F --json | head -c 1`) ends
/// quietly on SIGPIPE, as other Unix tools do, instead of a panic in `println!` (Rust ignores
/// SIGPIPE by default). The daemon commands keep it ignored: they write to sockets.
fn default_sigpipe() {
    #[cfg(unix)]
    // SAFETY: called first in `main`, before any other thread exists; `SIG_DFL` is a valid
    // disposition for SIGPIPE.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}
