//! `swarm-sim`: parse the command line and hand over to the library.

use clap::Parser;

fn main() -> std::process::ExitCode {
    if !swarm_reid_sim::malloc::fix_thresholds() {
        eprintln!("swarm-sim: warning: the allocator refused its thresholds (memory figures may be higher)");
    }
    let cli = swarm_reid_sim::cli::Cli::parse();
    match swarm_reid_sim::cli::run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("swarm-sim: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
