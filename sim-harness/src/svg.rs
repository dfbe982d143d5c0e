//! Minimal SVG charts (line plots, a meeting graph, a timeline): enough for the paper's
//! figures without a plotting stack. Hand-written because the figures are a few lines and
//! circles; `plotters` would add a font and image stack for that.

use std::fmt::Write;

const W: f64 = 640.0;
const H: f64 = 400.0;
const M: f64 = 50.0;
const COLOURS: [&str; 6] = ["#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b"];

fn esc(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

/// A line chart: `series` of (name, points), axes from the data (y from 0).
pub fn lines(
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[(String, Vec<(f64, f64)>)],
    y_max: Option<f64>,
) -> String {
    let styled: Vec<Line<'_>> =
        series.iter().enumerate().map(|(i, (n, p))| Line { legend: n, points: p, colour: i, dashed: false }).collect();
    chart(title, x_label, y_label, &styled, y_max)
}

/// A line chart of pairs: each (name, solid points, dashed points) in one colour, e.g. a
/// figure and its strict twin.
pub fn line_pairs(title: &str, x_label: &str, y_label: &str, series: &[Pair], y_max: Option<f64>) -> String {
    let styled: Vec<Line<'_>> = series
        .iter()
        .enumerate()
        .flat_map(|(i, (n, a, b))| {
            [
                Line { legend: n, points: a, colour: i, dashed: false },
                Line { legend: "", points: b, colour: i, dashed: true },
            ]
        })
        .collect();
    chart(title, x_label, y_label, &styled, y_max)
}

/// (name, solid points, dashed points) for [`line_pairs`].
pub type Pair = (String, Vec<(f64, f64)>, Vec<(f64, f64)>);

/// One drawn line; an empty legend is not listed.
struct Line<'a> {
    legend: &'a str,
    points: &'a [(f64, f64)],
    colour: usize,
    dashed: bool,
}

fn chart(title: &str, x_label: &str, y_label: &str, series: &[Line<'_>], y_max: Option<f64>) -> String {
    let pts = series.iter().flat_map(|l| l.points.iter());
    let (mut x0, mut x1, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, 0.0f64);
    for &(x, y) in pts {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y1 = y1.max(y);
    }
    if !x0.is_finite() {
        (x0, x1) = (0.0, 1.0);
    }
    if x1 <= x0 {
        x1 = x0 + 1.0;
    }
    let y1 = y_max.unwrap_or(if y1 > 0.0 { y1 * 1.05 } else { 1.0 });
    let sx = |x: f64| M + (x - x0) / (x1 - x0) * (W - 2.0 * M);
    let sy = |y: f64| H - M - y / y1 * (H - 2.0 * M);
    let mut s = header(title);
    axes(&mut s, x_label, y_label, (x0, x1), (0.0, y1));
    let mut legend = 0;
    for &Line { legend: name, points: p, colour, dashed } in series {
        let c = COLOURS[colour % COLOURS.len()];
        let path: Vec<String> = p.iter().map(|&(x, y)| format!("{:.1},{:.1}", sx(x), sy(y))).collect();
        let dash = if dashed { r#" stroke-dasharray="6,4""# } else { "" };
        let _ =
            writeln!(s, r#"<polyline fill="none" stroke="{c}" stroke-width="2"{dash} points="{}"/>"#, path.join(" "));
        if !name.is_empty() {
            let _ = writeln!(
                s,
                r#"<text x="{:.0}" y="{:.0}" fill="{c}" font-size="12">{}</text>"#,
                W - M - 150.0,
                M + 16.0 * legend as f64,
                esc(name)
            );
            legend += 1;
        }
    }
    s.push_str("</svg>\n");
    s
}

fn header(title: &str) -> String {
    format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{W}\" height=\"{H}\" font-family=\"sans-serif\">\n<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n<text x=\"{:.0}\" y=\"24\" font-size=\"15\" text-anchor=\"middle\">{}</text>\n",
        W / 2.0,
        esc(title)
    )
}

/// A tick label with as many decimals as the axis' span needs.
fn tick(v: f64, span: f64) -> String {
    let decimals = if span >= 20.0 {
        0
    } else if span >= 2.0 {
        1
    } else {
        2
    };
    format!("{v:.decimals$}")
}

fn axes(s: &mut String, x_label: &str, y_label: &str, (x0, x1): (f64, f64), (y0, y1): (f64, f64)) {
    let _ = writeln!(s, r#"<line x1="{M}" y1="{}" x2="{}" y2="{}" stroke="black"/>"#, H - M, W - M, H - M);
    let _ = writeln!(s, r#"<line x1="{M}" y1="{M}" x2="{M}" y2="{}" stroke="black"/>"#, H - M);
    for k in 0..=4 {
        let f = k as f64 / 4.0;
        let (x, y) = (M + f * (W - 2.0 * M), H - M - f * (H - 2.0 * M));
        let (xv, yv) = (tick(x0 + f * (x1 - x0), x1 - x0), tick(y0 + f * (y1 - y0), y1 - y0));
        let _ =
            writeln!(s, r#"<text x="{x:.0}" y="{:.0}" font-size="11" text-anchor="middle">{xv}</text>"#, H - M + 15.0);
        let _ =
            writeln!(s, r#"<text x="{:.0}" y="{:.0}" font-size="11" text-anchor="end">{yv}</text>"#, M - 4.0, y + 4.0);
    }
    let _ = writeln!(
        s,
        r#"<text x="{:.0}" y="{:.0}" font-size="12" text-anchor="middle">{}</text>"#,
        W / 2.0,
        H - 12.0,
        esc(x_label)
    );
    let _ = writeln!(
        s,
        r#"<text x="14" y="{:.0}" font-size="12" text-anchor="middle" transform="rotate(-90 14 {:.0})">{}</text>"#,
        H / 2.0,
        H / 2.0,
        esc(y_label)
    );
}

/// Robots on a circle; an edge per pair that met, its width growing with the number of meetings.
pub fn meeting_graph(title: &str, robots: usize, counts: &[((u32, u32), usize)]) -> String {
    let mut s = header(title);
    let (cx, cy, r) = (W / 2.0, H / 2.0 + 10.0, H / 2.0 - 60.0);
    let pos = |i: u32| {
        let a = std::f64::consts::TAU * i as f64 / robots.max(1) as f64;
        (cx + r * a.cos(), cy + r * a.sin())
    };
    let max = counts.iter().map(|c| c.1).max().unwrap_or(1).max(1) as f64;
    for &((a, b), n) in counts {
        let ((x1, y1), (x2, y2)) = (pos(a), pos(b));
        let _ = writeln!(
            s,
            r##"<line x1="{x1:.1}" y1="{y1:.1}" x2="{x2:.1}" y2="{y2:.1}" stroke="#1f77b4" stroke-opacity="0.7" stroke-width="{:.1}"><title>{n} meetings</title></line>"##,
            1.0 + 9.0 * n as f64 / max
        );
    }
    for i in 0..robots as u32 {
        let (x, y) = pos(i);
        let _ = writeln!(s, r##"<circle cx="{x:.1}" cy="{y:.1}" r="14" fill="#ff7f0e"/>"##);
        let _ = writeln!(s, r#"<text x="{x:.1}" y="{:.1}" font-size="12" text-anchor="middle">{i}</text>"#, y + 4.0);
    }
    s.push_str("</svg>\n");
    s
}

/// One row per robot pair, a bar per meeting interval.
pub fn timeline(title: &str, duration: f64, meetings: &[(u32, u32, f64, f64)]) -> String {
    let mut pairs: Vec<(u32, u32)> = meetings.iter().map(|m| (m.0, m.1)).collect();
    pairs.sort();
    pairs.dedup();
    let mut s = header(title);
    axes(&mut s, "time (s)", "robot pair", (0.0, duration), (0.0, pairs.len() as f64));
    let row_h = (H - 2.0 * M) / pairs.len().max(1) as f64;
    for &(a, b, t0, t1) in meetings {
        let Ok(row) = pairs.binary_search(&(a, b)) else { continue };
        let x = M + t0 / duration.max(1e-9) * (W - 2.0 * M);
        let w = ((t1 - t0) / duration.max(1e-9) * (W - 2.0 * M)).max(1.0);
        let y = H - M - (row + 1) as f64 * row_h;
        let _ = writeln!(
            s,
            r##"<rect x="{x:.1}" y="{y:.1}" width="{w:.1}" height="{:.1}" fill="#2ca02c"/>"##,
            (row_h * 0.8).max(1.0)
        );
    }
    s.push_str("</svg>\n");
    s
}
