//! `swarm-sim`: parse the command line and hand over to the library.

use clap::Parser;

fn main() -> std::process::ExitCode {
    // Before any thread starts (see `zenoh_threads`).
    swarm_reid_sim::fleet::zenoh_threads::for_this_process();
    // (Parsing starts no thread; the allocator is set before any does.)
    let cli = swarm_reid_sim::cli::Cli::parse();
    if !swarm_reid_sim::malloc::fix_thresholds(cli.arenas()) {
        eprintln!("swarm-sim: warning: the allocator refused its thresholds (memory figures may be higher)");
    }
    match swarm_reid_sim::cli::run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("swarm-sim: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
