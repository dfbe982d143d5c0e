//! `runs.csv`: one row per run, every factor and figure (timing is in `timing.csv`, so the rows
//! are a pure function of the grid). The columns are the fields of [`Row`], written by the `csv`
//! crate (quoting and the header come from the struct, not a format string kept in step with it
//! by hand).

use crate::report::RunReport;
use serde::Serialize;
use swarm_reid_core::Strategy;

/// Figures rounded to six decimals: the file stays readable and its rows compare as text.
fn r6(x: f64) -> f64 {
    (x * 1e6).round() / 1e6
}

fn r3(x: f64) -> f64 {
    (x * 1e3).round() / 1e3
}

/// One line of `runs.csv`. Empty cells: a radius without communication, an agreement or a
/// complete fraction that does not exist.
#[derive(Serialize)]
struct Row<'a> {
    method: &'a str,
    people: usize,
    robots: usize,
    obstacles: bool,
    behaviour: &'a str,
    comm: Strategy,
    /// Metres; "inf" for a radio without a range limit.
    radius: Option<String>,
    optimize: bool,
    precision: &'static str,
    seed: u64,
    loss: f64,
    cmc1: f64,
    cmc5: f64,
    cmc10: f64,
    map: f64,
    strict_cmc1: f64,
    strict_map: f64,
    skipped_fraction: f64,
    robots_scored: usize,
    classes: f64,
    identities: f64,
    purity: f64,
    fragmentation: f64,
    queries: usize,
    true_detections: u64,
    /// The query set's fingerprint, hex: rows that share it scored the same queries.
    query_set: String,
    observations: u64,
    meetings: usize,
    meetings_per_sec: f64,
    mean_meeting_secs: f64,
    offers: u64,
    bytes_total: u64,
    bytes_per_meeting: f64,
    swarm_id_agreement: Option<f64>,
    /// Bytes/s, or "unlimited".
    capacity: String,
    complete_fraction: Option<f64>,
    bytes_dropped: u64,
}

impl<'a> Row<'a> {
    fn of(r: &'a RunReport) -> Row<'a> {
        Row {
            method: &r.method,
            people: r.people,
            robots: r.robots,
            obstacles: r.obstacles,
            behaviour: &r.behaviour,
            comm: r.comm,
            radius: (r.comm != Strategy::None).then(|| r.radius.map_or("inf".into(), |v| v.to_string())),
            optimize: r.optimize,
            precision: r.precision.as_str(),
            seed: r.seed,
            loss: r.loss,
            cmc1: r6(r.cmc1),
            cmc5: r6(r.cmc5),
            cmc10: r6(r.cmc10),
            map: r6(r.map),
            strict_cmc1: r6(r.strict_cmc1),
            strict_map: r6(r.strict_map),
            skipped_fraction: r6(r.skipped_fraction),
            robots_scored: r.robots_scored,
            classes: r3(r.classes),
            identities: r3(r.identities),
            purity: r6(r.purity),
            fragmentation: r6(r.fragmentation),
            queries: r.queries,
            true_detections: r.true_detections,
            query_set: format!("{:016x}", r.query_set),
            observations: r.observations,
            meetings: r.meetings,
            meetings_per_sec: r6(r.meetings_per_sec),
            mean_meeting_secs: r3(r.mean_meeting_secs),
            offers: r.offers,
            bytes_total: r.bytes_total,
            bytes_per_meeting: (r.bytes_per_meeting * 10.0).round() / 10.0,
            swarm_id_agreement: r.swarm_id_agreement.map(r6),
            capacity: r.capacity.map_or("unlimited".into(), |c| c.to_string()),
            complete_fraction: r.complete_fraction.map(r6),
            bytes_dropped: r.bytes_dropped,
        }
    }
}

/// `runs.csv` of `reports`, header first.
pub fn csv(reports: &[RunReport]) -> String {
    let mut w = ::csv::Writer::from_writer(Vec::new());
    for r in reports {
        // Writing plain numbers and strings into memory cannot fail.
        w.serialize(Row::of(r)).expect("a row serialises");
    }
    let bytes = w.into_inner().expect("an in-memory writer flushes");
    String::from_utf8(bytes).expect("the rows are UTF-8")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_header_names_every_field_and_empty_cells_stay_empty() {
        let mut r = crate::swarm::run(
            &crate::run_config::RunConfig {
                duration_secs: 20.0,
                strategy: Strategy::None,
                min_queries: 10,
                ..Default::default()
            },
            |_| {},
        );
        r.method = "a,b".into();
        let text = csv(&[r]);
        let mut lines = text.lines();
        let header: Vec<&str> = lines.next().unwrap().split(',').collect();
        assert_eq!(header.len(), 37, "{header:?}");
        assert_eq!(header[..3], ["method", "people", "robots"]);
        let row = lines.next().unwrap();
        // The comma in the method is quoted; no radius without communication; no agreement.
        assert!(row.starts_with("\"a,b\",25,4,false,random-walk,none,,"), "{row}");
        let mut reader = ::csv::Reader::from_reader(text.as_bytes());
        let rec = reader.records().next().unwrap().unwrap();
        assert_eq!(rec.len(), header.len());
        assert_eq!(&rec[0], "a,b");
    }
}
