//! `cargo bench -p swarm-reid-e2e --bench fuzz [-- CASES]`: the fuzz targets at volume
//! (10^6 cases each by default), outside the test command. Exits 1 on any panic.

use swarm_reid_e2e::fuzz::{fuzz, targets};

#[allow(clippy::disallowed_methods)] // wall-clock time of the run, reported
fn main() {
    let cases: u64 = std::env::args().skip(1).find_map(|a| a.parse().ok()).unwrap_or(1_000_000);
    let mut failed = false;
    for t in targets() {
        let t0 = std::time::Instant::now();
        let o = fuzz(&t, cases, 0x5eed);
        println!(
            "{:<30} {} cases in {:.1} s: {} accepted, {} panics, refused {:?}",
            t.name,
            o.cases,
            t0.elapsed().as_secs_f64(),
            o.ok,
            o.panics,
            o.refused
        );
        if o.panics > 0 {
            println!("  first panic on {:?}", o.first_panic);
            failed = true;
        }
    }
    if failed {
        std::process::exit(1);
    }
}
