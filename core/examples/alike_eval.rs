//! Floors that look like walls (issue 22, item 2): generated scenes whose floor is drawn with
//! the walls' material ([`Appearance::LikeWalls`]), scored without a semantic prior and with a
//! simulated one fooled by the likeness: it knows the floor (0.85) except a patch in the middle
//! of it, 1.2–4 m ahead and within 0.7 m of the optical axis, which it calls wall (0.1), as
//! the parking garage's prior does. Prints mean IoU and the share of the patch's pixels called
//! free, with the plane fill (`cues.plane_fill`) off and on.
//!
//! `cargo run --release -p freespace-core --example alike_eval -- [n_seeds]`
//! (`ALIKE_DUMP=DIR`: each scene's photo as PPM and free-space mask as PGM, for `freespace
//! label` with real models after conversion to PNG.)
use freespace_core::image::Mask;
use freespace_core::metrics::{confusion, summarize};
use freespace_core::pipeline::{run, PipelineInput, PipelineParams};
use freespace_core::scene::{render, Appearance, Scene, SceneKind, SceneParams};

/// 0.85 on the floor, 0.1 on the hole, 0.05 elsewhere, with a little deterministic texture.
fn fooled_prior(s: &Scene, hole: &Mask) -> Vec<f32> {
    let w = s.free.width();
    (0..s.free.as_slice().len())
        .map(|i| {
            let wobble = 0.05 * (((i % w) as f32 * 0.37).sin() * ((i / w) as f32 * 0.23).cos());
            let base = if hole.as_slice()[i] {
                0.1
            } else if s.free.as_slice()[i] {
                0.85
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
    let dump = std::env::var("ALIKE_DUMP").ok();
    if let Some(d) = &dump {
        std::fs::create_dir_all(d).expect("dump folder");
    }
    let off = {
        let mut p = PipelineParams::default();
        p.cues.plane_fill = false;
        p
    };
    let on = {
        let mut p = PipelineParams::default();
        p.cues.plane_fill = true;
        p
    };
    for appearance in [Appearance::Standard, Appearance::LikeWalls] {
        for fooled in [false, true] {
            for (name, p) in [("fill off", &off), ("fill on ", &on)] {
                let mut conf = Vec::new();
                let mut names = Vec::new();
                let (mut hole_px, mut hole_free) = (0usize, 0usize);
                for seed in 0..n {
                    for kind in [SceneKind::Corridor, SceneKind::Room] {
                        let s = render(&SceneParams { seed, kind, appearance, ..Default::default() });
                        let hm = s.floor_patch(1.2, 4.0, 0.7);
                        let sem = fooled.then(|| fooled_prior(&s, &hm));
                        let input = PipelineInput {
                            rgb: &s.rgb,
                            depth: Some(&s.depth),
                            intrinsics: s.intrinsics,
                            features: &[],
                            semantic_prior: sem.as_deref(),
                        };
                        let out = run(&input, p).expect("pipeline");
                        conf.push(confusion(&out.mask, &s.free, None).expect("same size"));
                        names.push(format!("{kind:?} {seed}"));
                        hole_px += hm.count();
                        hole_free += hm.as_slice().iter().zip(out.mask.as_slice()).filter(|(a, b)| **a && **b).count();
                        if let (Some(d), false, true) = (&dump, fooled, std::ptr::eq(p, &off)) {
                            let (w, h) = (s.rgb.width(), s.rgb.height());
                            let stem = format!("{d}/{appearance:?}_{kind:?}_{seed}");
                            let mut ppm = format!("P6\n{w} {h}\n255\n").into_bytes();
                            ppm.extend_from_slice(s.rgb.as_raw());
                            std::fs::write(format!("{stem}.ppm"), ppm).expect("write photo");
                            let mut pgm = format!("P5\n{w} {h}\n255\n").into_bytes();
                            pgm.extend(s.free.as_slice().iter().map(|&f| if f { 255u8 } else { 0 }));
                            std::fs::write(format!("{stem}.pgm"), pgm).expect("write mask");
                        }
                    }
                }
                let sm = summarize(&conf);
                println!(
                    "{appearance:?}, prior {:<6} {name}: mean IoU {:.3}  min {:.3}  patch called free {:.1} % of {} px",
                    if fooled { "fooled" } else { "none" },
                    sm.mean_iou,
                    conf.iter().map(|c| c.iou()).fold(1.0, f64::min),
                    100.0 * hole_free as f64 / hole_px.max(1) as f64,
                    hole_px
                );
                let mut worst: Vec<(f64, &String)> = conf.iter().map(|c| c.iou()).zip(&names).collect();
                worst.sort_by(|a, b| a.0.total_cmp(&b.0));
                let w3: Vec<String> = worst.iter().take(3).map(|(v, n)| format!("{n}: {v:.3}")).collect();
                println!("    lowest: {}", w3.join(", "));
            }
        }
    }
}
