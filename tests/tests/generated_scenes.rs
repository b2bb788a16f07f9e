//! End to end on generated RGB-D scenes (the repository's own fixtures, exact ground truth):
//! the depth-guided default pipeline must reach IoU ≥ 0.9 on a fixed seed set at 640×480.
use freespace_core::metrics::{confusion, summarize, Confusion};
use freespace_core::pipeline::{run, PipelineInput, PipelineParams};
use freespace_core::scene::{render, SceneKind, SceneParams};

fn evaluate(p: &PipelineParams, with_depth: bool, seeds: std::ops::Range<u64>) -> Vec<Confusion> {
    let mut out = Vec::new();
    for seed in seeds {
        for kind in [SceneKind::Corridor, SceneKind::Room] {
            let s = render(&SceneParams { width: 640, height: 480, seed, kind, ..Default::default() });
            let input = PipelineInput {
                rgb: &s.rgb,
                depth: with_depth.then_some(&s.depth),
                intrinsics: s.intrinsics,
                features: &[],
                semantic_prior: None,
            };
            let r = run(&input, p).expect("pipeline runs");
            out.push(confusion(&r.mask, &s.free, None).expect("same size"));
        }
    }
    out
}

#[test]
fn depth_guided_default_reaches_0_9_iou() {
    let c = evaluate(&PipelineParams::default(), true, 100..110);
    let s = summarize(&c);
    println!("default mode, 20 generated scenes (seeds 100..110 x corridor/room): mean IoU {:.3}, pooled {:.3}", s.mean_iou, s.pooled_iou);
    assert!(s.mean_iou >= 0.9, "mean IoU {:.3}", s.mean_iou);
    assert!(c.iter().all(|c| c.iou() >= 0.75), "a scene fell below 0.75: {:?}", c.iter().map(|c| c.iou()).collect::<Vec<_>>());
}

#[test]
fn depth_beats_rgb_only_and_the_literal_paper_rule() {
    // The literal "largest depth" rule picks the far wall on these scenes, as on real photos.
    let geo = summarize(&evaluate(&PipelineParams::default(), true, 200..203)).mean_iou;
    let rgb = summarize(&evaluate(&PipelineParams::default(), false, 200..203)).mean_iou;
    let paper = summarize(&evaluate(&PipelineParams::paper(), true, 200..203)).mean_iou;
    println!("geometric {geo:.3}, rgb-only {rgb:.3}, paper-literal {paper:.3}");
    assert!(geo > rgb && geo > paper);
}

/// Scenes with raised surfaces (a low table or bed ahead, a bench and a sill along the walls;
/// `SceneParams::raised_surfaces`) seen from 1.2 m, where their tops are in view: at most 2 %
/// of the tops' pixels are called free, without a semantic prior and with one that hesitates
/// on them (0.65 on the tops, 0.85 on the floor). The single RANSAC plane without the raised
/// veto (the rule before issue 22) called about 40 % of them free without a prior.
#[test]
fn raised_surfaces_are_not_free() {
    use freespace_core::geometry::FloorRule;
    let old = {
        let mut p = PipelineParams::default();
        p.ground.floor_rule = FloorRule::Largest;
        p.cues.raised_veto = false;
        p
    };
    for (name, p, prior) in [
        ("default, no prior", PipelineParams::default(), None),
        ("default, hesitant prior", PipelineParams::default(), Some(0.65f32)),
        ("single plane, no veto, no prior", old, None),
    ] {
        let (mut tops_px, mut tops_free) = (0usize, 0usize);
        let mut conf = Vec::new();
        for seed in 100..106 {
            for kind in [SceneKind::Corridor, SceneKind::Room] {
                let s = render(&SceneParams { width: 640, height: 480, seed, kind, camera_height_m: 1.2, raised_surfaces: true, ..Default::default() });
                let tops = s.raised_tops(0.2);
                let sem: Option<Vec<f32>> = prior.map(|t| {
                    s.free.as_slice().iter().zip(tops.as_slice()).map(|(&f, &r)| if f { 0.85 } else if r { t } else { 0.05 }).collect()
                });
                let input = PipelineInput { rgb: &s.rgb, depth: Some(&s.depth), intrinsics: s.intrinsics, features: &[], semantic_prior: sem.as_deref() };
                let r = run(&input, &p).expect("pipeline runs");
                tops_px += tops.count();
                tops_free += tops.as_slice().iter().zip(r.mask.as_slice()).filter(|(t, m)| **t && **m).count();
                conf.push(confusion(&r.mask, &s.free, None).expect("same size"));
            }
        }
        let share = tops_free as f64 / tops_px.max(1) as f64;
        let miou = summarize(&conf).mean_iou;
        println!("{name}: raised tops called free {:.2} % of {tops_px} px, mean IoU {miou:.3}", 100.0 * share);
        assert!(tops_px > 20_000, "too few raised-top pixels in view: {tops_px}");
        if name.starts_with("default") {
            assert!(share <= 0.02, "{name}: {:.2} % of the raised tops called free", 100.0 * share);
        } else {
            assert!(share > 0.1, "{name}: the old rule called only {:.2} % free: the scenes no longer test it", 100.0 * share);
        }
    }
}

/// The paper's rule read both ways (issue 22): the literal "largest depth" cluster is the far
/// wall on these scenes; the largest-disparity (nearest) cluster, the other reading of the
/// Monodepth2 output, overlaps the floor far more, but stays below the default.
#[test]
fn paper_rule_nearest_reading_beats_the_literal_one() {
    use freespace_core::pipeline::PaperRule;
    let far = summarize(&evaluate(&PipelineParams::paper(), true, 200..203)).mean_iou;
    let near = summarize(&evaluate(&PipelineParams { paper_rule: PaperRule::Nearest, ..PipelineParams::paper() }, true, 200..203)).mean_iou;
    let geo = summarize(&evaluate(&PipelineParams::default(), true, 200..203)).mean_iou;
    println!("paper farthest {far:.3}, paper nearest {near:.3}, default {geo:.3}");
    assert!(near > far + 0.1 && geo > near, "farthest {far:.3}, nearest {near:.3}, default {geo:.3}");
}

/// Floors that look like walls (issue 22, item 2): on `Appearance::LikeWalls` scenes (the floor
/// drawn in the walls' material) a semantic prior fooled by the likeness calls a patch in the
/// middle of the floor wall (0.1; 1.2–4 m ahead, within 0.7 m of the axis; 0.85 on the rest of
/// the floor). The plane decides there (`cues.plane_fill`, the default): most of the patch is
/// free again, where without the fill none of it is; without a prior the fill changes nothing.
#[test]
fn floors_that_look_like_walls_are_decided_by_the_plane() {
    use freespace_core::scene::Appearance;
    let mut off = PipelineParams::default();
    off.cues.plane_fill = false;
    let on = PipelineParams::default();
    assert!(on.cues.plane_fill, "the plane fill is the default");
    let (mut patch_px, mut free_off, mut free_on) = (0usize, 0usize, 0usize);
    let (mut c_off, mut c_on) = (Vec::new(), Vec::new());
    for seed in 100..106 {
        for kind in [SceneKind::Corridor, SceneKind::Room] {
            let s = render(&SceneParams { width: 640, height: 480, seed, kind, appearance: Appearance::LikeWalls, ..Default::default() });
            let patch = s.floor_patch(1.2, 4.0, 0.7);
            let sem: Vec<f32> = s
                .free
                .as_slice()
                .iter()
                .zip(patch.as_slice())
                .map(|(&f, &h)| if h { 0.1 } else if f { 0.85 } else { 0.05 })
                .collect();
            for (p, conf, free) in [(&off, &mut c_off, &mut free_off), (&on, &mut c_on, &mut free_on)] {
                let input = PipelineInput { rgb: &s.rgb, depth: Some(&s.depth), intrinsics: s.intrinsics, features: &[], semantic_prior: Some(&sem) };
                let r = run(&input, p).expect("pipeline runs");
                *free += patch.as_slice().iter().zip(r.mask.as_slice()).filter(|(a, b)| **a && **b).count();
                conf.push(confusion(&r.mask, &s.free, None).expect("same size"));
            }
            // Without a prior the fill is off (`plane_fill_without_prior`): the same mask.
            let bare = PipelineInput { rgb: &s.rgb, depth: Some(&s.depth), intrinsics: s.intrinsics, features: &[], semantic_prior: None };
            assert_eq!(run(&bare, &on).expect("pipeline runs").mask, run(&bare, &off).expect("pipeline runs").mask);
            patch_px += patch.count();
        }
    }
    let (m_off, m_on) = (summarize(&c_off).mean_iou, summarize(&c_on).mean_iou);
    let (s_off, s_on) = (free_off as f64 / patch_px.max(1) as f64, free_on as f64 / patch_px.max(1) as f64);
    println!("fooled prior on floors like walls: fill off {m_off:.3} ({:.1} % of the patch free), on {m_on:.3} ({:.1} %), {patch_px} patch px", 100.0 * s_off, 100.0 * s_on);
    assert!(patch_px > 100_000, "the patch is too small to test: {patch_px} px");
    assert!(s_off < 0.05, "without the fill {:.1} % of the patch is free: the prior no longer fools the labeller", 100.0 * s_off);
    assert!(s_on >= 0.6 && m_on >= m_off + 0.2, "the fill: {:.1} % of the patch free, mean IoU {m_off:.3} -> {m_on:.3}", 100.0 * s_on);
}
