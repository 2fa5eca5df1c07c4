//! Contract: `run` writes trajectories.png/svg (Fig. 1) and connectivity.png/svg (Fig. 2), and
//! `batch` writes histograms of reach time and closest-pair distance and an overlay of all paths;
//! every PNG decodes, has the stated size and is not blank, and every SVG carries its title text
//! (drawn with the bundled font, so it reads the same on a machine without fonts).

mod common;
use common::bin;
use std::path::Path;

/// Decodes a PNG and checks it is a real picture: more than 2% of pixels off-white and more
/// than 20 distinct colours (a blank or one-colour image fails both).
fn assert_picture(path: &Path) {
    let img = image::open(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .to_rgb8();
    assert!(
        img.width() >= 600 && img.height() >= 400,
        "{}: {}×{}",
        path.display(),
        img.width(),
        img.height()
    );
    let total = (img.width() * img.height()) as usize;
    let inked = img
        .pixels()
        .filter(|p| p.0.iter().any(|&c| c < 240))
        .count();
    assert!(
        inked * 50 > total,
        "{}: only {inked} of {total} pixels drawn",
        path.display()
    );
    let colours: std::collections::HashSet<[u8; 3]> = img.pixels().map(|p| p.0).collect();
    assert!(
        colours.len() > 20,
        "{}: {} colours",
        path.display(),
        colours.len()
    );
}

fn assert_svg(path: &Path, title: &str) {
    let svg = std::fs::read_to_string(path).unwrap();
    assert!(
        svg.starts_with("<svg") || svg.contains("<svg "),
        "{}",
        path.display()
    );
    assert!(
        svg.contains("<text") && svg.contains(title),
        "{} lacks the title {title}",
        path.display()
    );
    assert!(svg.trim_end().ends_with("</svg>"));
}

#[test]
fn run_writes_both_paper_figures() {
    let d = tempfile::tempdir().unwrap();
    let o = bin()
        .args([
            "run",
            "--backend",
            "cpu",
            "--set",
            "sim.horizon=80",
            "--snapshots",
            "0,50,75",
            "--record-every",
            "10",
            "--out",
        ])
        .arg(d.path())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_picture(&d.path().join("trajectories.png"));
    assert_picture(&d.path().join("connectivity.png"));
    assert_svg(
        &d.path().join("trajectories.svg"),
        "Trajectories and communication graphs",
    );
    assert_svg(&d.path().join("trajectories.svg"), "t = 50");
    assert_svg(&d.path().join("connectivity.svg"), "Algebraic connectivity");
}

#[test]
fn batch_writes_histograms_and_the_overlay() {
    let d = tempfile::tempdir().unwrap();
    let o = bin()
        .args([
            "batch",
            "--backend",
            "cpu",
            "--runs",
            "6",
            "--set",
            "sim.horizon=6",
            "--out",
        ])
        .arg(d.path())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for (stem, title) in [
        ("reach_time_hist", "Reach time"),
        ("closest_pair_hist", "Closest pair distance"),
        ("paths_overlay", "Paths of 6 runs"),
    ] {
        assert_picture(&d.path().join(format!("{stem}.png")));
        assert_svg(&d.path().join(format!("{stem}.svg")), title);
    }
}
