//! The evaluation must reproduce evo and rpg_trajectory_evaluation on the shared reference case
//! (`shared/data/eval/V1_02_rpg`, values in shared/README.md) to 1e-14 relative, in the library
//! and through `rpeod eval --json`.

mod common;

use common::{json, rel, rpeod, shared};
use rpeod::dataset::trajectory::read_tum;
use rpeod::eval::{AlignMode, EvalOptions, evaluate};

const PAIRS: usize = 1355;
const SE3: f64 = 0.06491964058008368;
const SIM3: f64 = 0.06187063208562845;
const ROT_SE3_DEG: f64 = 3.02124508013928;
const POSYAW: f64 = 0.06544980098966469;
const TOL: f64 = 1e-14;

fn case() -> Option<(std::path::PathBuf, std::path::PathBuf)> {
    let dir = shared("data/eval/V1_02_rpg")?;
    Some((
        dir.join("stamped_groundtruth.txt"),
        dir.join("stamped_traj_estimate.txt"),
    ))
}

#[test]
fn library_reproduces_reference_values() {
    let Some((gt, est)) = case() else { return };
    let gt = read_tum(&gt).unwrap();
    let est = read_tum(&est).unwrap();
    for (align, want) in [
        (AlignMode::Se3, SE3),
        (AlignMode::Sim3, SIM3),
        (AlignMode::Posyaw, POSYAW),
    ] {
        let r = evaluate(
            &gt,
            &est,
            &EvalOptions {
                align,
                ..Default::default()
            },
        )
        .unwrap()
        .report;
        assert_eq!(r.pairs, PAIRS, "{align}");
        assert!(
            rel(r.ate_rmse_m, want) < TOL,
            "{align}: {} vs {want}",
            r.ate_rmse_m
        );
        if align == AlignMode::Se3 {
            assert!(
                rel(r.rot_rmse_deg, ROT_SE3_DEG) < TOL,
                "rotation {}",
                r.rot_rmse_deg
            );
            assert_eq!(r.scale, 1.0);
        }
        if align == AlignMode::Sim3 {
            assert!((r.scale - 1.0).abs() > 1e-4, "sim3 should find a scale");
        }
    }
    // Without alignment the error must be larger than with any alignment.
    let none = evaluate(
        &gt,
        &est,
        &EvalOptions {
            align: AlignMode::None,
            ..Default::default()
        },
    )
    .unwrap()
    .report;
    assert!(none.ate_rmse_m > SE3);
}

#[test]
fn cli_json_reproduces_reference_values() {
    let Some((gt, est)) = case() else { return };
    let (gt, est) = (gt.to_str().unwrap(), est.to_str().unwrap());
    for (align, want) in [("se3", SE3), ("sim3", SIM3), ("posyaw", POSYAW)] {
        let j = json(&rpeod(&[
            "eval", "--gt", gt, "--est", est, "--align", align, "--json",
        ]));
        assert_eq!(j["pairs"], PAIRS, "{align}");
        assert_eq!(j["align"], align);
        let ate = j["ate_rmse_m"].as_f64().unwrap();
        assert!(rel(ate, want) < TOL, "{align}: {ate} vs {want}");
        for key in ["ate_mean_m", "ate_max_m", "rot_rmse_deg", "scale"] {
            assert!(j[key].as_f64().is_some_and(f64::is_finite), "{key} missing");
        }
        assert!(j["ate_mean_m"].as_f64().unwrap() <= ate);
        assert!(j["ate_max_m"].as_f64().unwrap() >= ate);
        if align == "se3" {
            assert!(rel(j["rot_rmse_deg"].as_f64().unwrap(), ROT_SE3_DEG) < TOL);
        }
    }
    // The default alignment is se3.
    let j = json(&rpeod(&["eval", "--gt", gt, "--est", est, "--json"]));
    assert!(rel(j["ate_rmse_m"].as_f64().unwrap(), SE3) < TOL);
    assert!(j["rpe"]["pairs"].as_u64().unwrap() > 1000);
}

#[test]
fn plots_are_written_as_svg_and_png() {
    let Some((gt, est)) = case() else { return };
    let dir = tempfile::tempdir().unwrap();
    let (gt, est) = (gt.to_str().unwrap(), est.to_str().unwrap());
    let plot_to = |p: &str| rpeod(&["eval", "--gt", gt, "--est", est, "--plot", p]);
    let svg = dir.path().join("plot.svg");
    let png = dir.path().join("plot.png");
    for p in [&svg, &png] {
        let o = plot_to(p.to_str().unwrap());
        assert!(o.status.success(), "{}", common::stderr(&o));
    }
    let text = std::fs::read_to_string(&svg).unwrap();
    assert!(text.contains("<svg") && text.contains("ground truth") && text.contains("<polyline"));
    let img = image::open(&png).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (1200, 1000));
    // Both trajectories are drawn: black and red pixels exist.
    let has = |c: [u8; 3]| img.pixels().any(|p| p.0 == c);
    assert!(has([0, 0, 0]) && has([255, 0, 0]));
    let bad = dir.path().join("plot.pdf");
    let o = plot_to(bad.to_str().unwrap());
    common::assert_clean_failure(&o, &["plot.pdf", "unsupported plot format"]);
    // A missing folder is named, without plotters' nested error wording.
    let missing = dir.path().join("no/such/plot.svg");
    let o = plot_to(missing.to_str().unwrap());
    common::assert_clean_failure(&o, &["no/such", "does not exist"]);
    assert!(!common::stderr(&o).contains("backend error"));
}
