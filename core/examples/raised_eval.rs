//! Raised surfaces (issue 22): generated scenes with and without `raised_surfaces`, at a
//! robot's camera height (0.6 m) and a hand-held one (1.2 m), scored as mean IoU and as the share of the
//! raised tops' pixels ([`Scene::raised_tops`], ≥ 0.2 m above the floor) called free, without
//! a semantic prior and with a simulated one that takes the tops for floor.
//!
//! `cargo run --release -p freespace-core --example raised_eval -- [n_seeds]`
//! (env `RAISED_RULE=lowest`, `RAISED_VETO=1`, `RAISED_CAP=0.4`, `RAISED_KNOWN_HEIGHT=1`: the
//! floor-plane parameters; with `RAISED_KNOWN_HEIGHT` the scene's true height is given;
//! `RAISED_NO_FILL=1`: the plane fill off)
//! (`RAISED_DUMP=DIR`: photo and mask of each scene as PPM).
use freespace_core::metrics::{confusion, summarize};
use freespace_core::pipeline::{run, PipelineInput, PipelineParams};
use freespace_core::scene::{render, Scene, SceneKind, SceneParams};

/// A semantic prior that knows the floor (0.85) but takes raised tops for floor too (`top`),
/// 0.05 elsewhere, with a little deterministic texture.
fn confused_prior(s: &Scene, top: f32) -> Vec<f32> {
    let tops = s.raised_tops(0.2);
    let w = s.free.width();
    (0..s.free.as_slice().len())
        .map(|i| {
            let wobble = 0.05 * (((i % w) as f32 * 0.37).sin() * ((i / w) as f32 * 0.23).cos());
            let base = if s.free.as_slice()[i] {
                0.85
            } else if tops.as_slice()[i] {
                top
            } else {
                0.05
            };
            (base + wobble).clamp(0.0, 1.0)
        })
        .collect()
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let n: u64 = args.first().and_then(|a| a.parse().ok()).unwrap_or(10);
    let mut p = PipelineParams::default();
    // Env: RAISED_RULE=lowest, RAISED_VETO=1, RAISED_CAP=0.4 (the floor-plane knobs).
    if std::env::var("RAISED_RULE").as_deref() == Ok("lowest") {
        p.ground.floor_rule = freespace_core::geometry::FloorRule::Lowest;
    }
    p.cues.raised_veto = std::env::var("RAISED_VETO").is_ok();
    if let Some(c) = std::env::var("RAISED_CAP").ok().and_then(|v| v.parse().ok()) {
        p.cues.raised_score_cap = c;
    }
    // RAISED_NO_FILL=1: without the plane fill of floors that look like walls (item 2).
    p.cues.plane_fill = std::env::var("RAISED_NO_FILL").is_err();
    let known = std::env::var("RAISED_KNOWN_HEIGHT").is_ok();
    let dump = std::env::var("RAISED_DUMP").ok();
    // (camera height, raised surfaces): the existing families first (the README's generated
    // scenes are camera 0.6 m without raised surfaces).
    for (cam_h, raised) in [(0.6f32, false), (0.6, true), (1.2, false), (1.2, true)] {
        let mut p = p.clone();
        if known {
            p.ground.camera_height_m = Some(cam_h);
        }
        for prior in [None, Some(0.65f32), Some(0.85)] {
            let mut conf = Vec::new();
            let (mut top_px, mut top_free) = (0usize, 0usize);
            for seed in 0..n {
                for kind in [SceneKind::Corridor, SceneKind::Room] {
                    let s = render(&SceneParams {
                        seed,
                        kind,
                        camera_height_m: cam_h,
                        raised_surfaces: raised,
                        ..Default::default()
                    });
                    let sem = prior.map(|t| confused_prior(&s, t));
                    let input = PipelineInput {
                        rgb: &s.rgb,
                        depth: Some(&s.depth),
                        intrinsics: s.intrinsics,
                        features: &[],
                        semantic_prior: sem.as_deref(),
                    };
                    let out = run(&input, &p).expect("pipeline");
                    conf.push(confusion(&out.mask, &s.free, None).expect("same size"));
                    let tops = s.raised_tops(0.2);
                    top_px += tops.count();
                    top_free += tops.as_slice().iter().zip(out.mask.as_slice()).filter(|(t, m)| **t && **m).count();
                    if let Some(d) = &dump {
                        let (w, h) = (s.rgb.width(), s.rgb.height());
                        let mut ppm = format!("P6\n{} {h}\n255\n", 2 * w).into_bytes();
                        for y in 0..h {
                            ppm.extend_from_slice(&s.rgb.as_raw()[3 * y * w..3 * (y + 1) * w]);
                            for x in 0..w {
                                let (f, m, t) = (s.free.get(x, y), out.mask.get(x, y), tops.get(x, y));
                                ppm.extend_from_slice(&[if m && !f { 255 } else if t { 120 } else { 0 }, if m { 200 } else { 0 }, if f { 200 } else { 0 }]);
                            }
                        }
                        let name = format!("{d}/h{cam_h}_r{raised}_p{}_{seed}_{kind:?}.ppm", prior.map_or(0.0, |t| t));
                        std::fs::write(name, ppm).expect("write dump");
                    }
                }
            }
            let sm = summarize(&conf);
            println!(
                "camera {cam_h} m, raised {raised:5}, prior {:<13} mean IoU {:.3}  min {:.3}  raised tops called free {:.2} % of {} px",
                prior.map_or("none".to_string(), |t| format!("tops at {t}")),
                sm.mean_iou,
                conf.iter().map(|c| c.iou()).fold(1.0, f64::min),
                100.0 * top_free as f64 / top_px.max(1) as f64,
                top_px
            );
        }
    }
}
