//! The ground grid (`freespace_core::grid::project_mask`) on generated corridor and room scenes
//! seen through a known mount, with the scenes' exact free-space masks and exact depth, scored
//! cell by cell against the scenes' geometry (`scene::ground_truth`: what lies at each floor
//! point and whether the camera has a line of sight to it), by distance band.
//!
//! A cell's truth comes from 4 × 4 points inside it (the outer ones 2 % of a cell from its sides): *visible floor* when all are open floor in
//! the camera's line of sight, *blocked* when none is floor (a wall, outside the walls, the
//! footprint of an obstacle), *hidden floor* when all are floor and none is seen, and *mixed*
//! otherwise (a cell on a wall's foot or on the edge of a shadow: not scored). A cell is in view
//! when its centre projects into the image.
//!
//! Targets (issue #19): at least 80 % of the in-view visible-floor cells known (free or
//! occupied), and at least 95 % of the known, scored cells right (free on visible floor,
//! occupied where it is blocked), over the corridor scenes.
use freespace_core::grid::{project_mask, CameraMount, GridParams, GroundFrame, GroundGrid, FREE, OCCUPIED, UNKNOWN};
use freespace_core::image::DepthMap;
use freespace_core::scene::{ground_truth, render, GroundKind, Scene, SceneKind, SceneParams};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Truth {
    VisibleFloor,
    Blocked,
    HiddenFloor,
    /// Part visible floor, part not floor: the visible foot of a wall or an obstacle.
    Foot,
    Mixed,
}

/// Upper ends of the distance bands (metres from the camera's foot).
const BANDS: [f32; 6] = [1.0, 2.0, 3.0, 5.0, 8.0, f32::INFINITY];
const BAND_NAMES: [&str; 6] = ["0-1 m", "1-2 m", "2-3 m", "3-5 m", "5-8 m", "8+ m"];

#[derive(Debug, Default, Clone, Copy)]
struct Band {
    /// In-view cells that are visible floor.
    floor: usize,
    /// Of those, known (free or occupied) and free.
    floor_known: usize,
    floor_free: usize,
    /// Known cells whose truth is not mixed, and of those the right ones.
    scored: usize,
    right: usize,
    /// Occupied cells, and of those the ones on a foot or blocked.
    occupied: usize,
    occupied_right: usize,
    /// In-view cells on a visible foot, and of those occupied.
    foot: usize,
    foot_occupied: usize,
    /// Free pixels whose floor point is inside the grid, and of those on a free cell.
    pixels: usize,
    pixels_on_free: usize,
}

impl Band {
    fn add(&mut self, o: &Band) {
        self.floor += o.floor;
        self.floor_known += o.floor_known;
        self.floor_free += o.floor_free;
        self.scored += o.scored;
        self.right += o.right;
        self.occupied += o.occupied;
        self.occupied_right += o.occupied_right;
        self.foot += o.foot;
        self.foot_occupied += o.foot_occupied;
        self.pixels += o.pixels;
        self.pixels_on_free += o.pixels_on_free;
    }
    fn known(&self) -> f64 {
        self.floor_known as f64 / self.floor.max(1) as f64
    }
    fn correct(&self) -> f64 {
        self.right as f64 / self.scored.max(1) as f64
    }
}

fn truths(params: &SceneParams, g: &GroundGrid) -> Vec<Truth> {
    // 4 × 4 points per cell, the outer ones 2 % of a cell from its sides.
    const AT: [f32; 4] = [0.02, 0.35, 0.65, 0.98];
    let mut points = Vec::with_capacity(g.cells.len() * AT.len() * AT.len());
    for j in 0..g.rows {
        for i in 0..g.columns {
            for b in AT {
                for a in AT {
                    points.push([
                        g.corner[0] + (i as f32 + a) * g.resolution_m,
                        g.corner[1] + (j as f32 + b) * g.resolution_m,
                    ]);
                }
            }
        }
    }
    let t = ground_truth(params, &points);
    t.chunks(AT.len() * AT.len())
        .map(|c| {
            let floor = c.iter().filter(|p| p.kind == GroundKind::Floor).count();
            let seen = c.iter().filter(|p| p.kind == GroundKind::Floor && p.visible).count();
            match (floor, seen) {
                (f, s) if f == c.len() && s == c.len() => Truth::VisibleFloor,
                (0, _) => Truth::Blocked,
                (f, 0) if f == c.len() => Truth::HiddenFloor,
                (f, s) if s > 0 && f < c.len() => Truth::Foot,
                _ => Truth::Mixed,
            }
        })
        .collect()
}

/// Scores one grid by band.
fn score(s: &Scene, params: &SceneParams, g: &GroundGrid) -> [Band; 6] {
    let truth = truths(params, g);
    let mut bands = [Band::default(); 6];
    let (w, h) = (s.free.width() as f32, s.free.height() as f32);
    for j in 0..g.rows {
        for i in 0..g.columns {
            let x = g.corner[0] + (i as f32 + 0.5) * g.resolution_m;
            let y = g.corner[1] + (j as f32 + 0.5) * g.resolution_m;
            let band = BANDS.iter().position(|&e| x.hypot(y) < e).unwrap_or(BANDS.len() - 1);
            let b = &mut bands[band];
            let pc = g.frame.to_camera(x, y);
            let in_view = pc[2] > 1e-3
                && s.intrinsics.project(pc).is_some_and(|(u, v)| {
                    let (u, v) = (u.round(), v.round());
                    u >= 0.0 && v >= 0.0 && u < w && v < h
                });
            let t = truth[j * g.columns + i];
            let got = g.cells[j * g.columns + i];
            if in_view && t == Truth::VisibleFloor {
                b.floor += 1;
                b.floor_known += usize::from(got != UNKNOWN);
                b.floor_free += usize::from(got == FREE);
            }
            if in_view && t == Truth::Foot {
                b.foot += 1;
                b.foot_occupied += usize::from(got == OCCUPIED);
            }
            if got != UNKNOWN && !matches!(t, Truth::Mixed | Truth::Foot) {
                b.scored += 1;
                let right = match got {
                    FREE => t == Truth::VisibleFloor,
                    OCCUPIED => t == Truth::Blocked,
                    _ => false,
                };
                b.right += usize::from(right);
            }
            if got == OCCUPIED {
                b.occupied += 1;
                b.occupied_right += usize::from(matches!(t, Truth::Blocked | Truth::Foot));
            }
        }
    }
    // Every free pixel's floor point (by the scene's own pitch and height), on the grid.
    let (sp, cp) = s.pitch_down_deg.to_radians().sin_cos();
    for v in 0..s.free.height() {
        for u in 0..s.free.width() {
            if !s.free.get(u, v) {
                continue;
            }
            let r = s.intrinsics.back_project(u as f32, v as f32, 1.0);
            let down = r[1] * cp + r[2] * sp;
            if down <= 1e-6 {
                continue;
            }
            let t = s.camera_height_m / down;
            let (x, y) = (t * (r[2] * cp - r[1] * sp), -t * r[0]);
            if let Some(cell) = g.at(x, y) {
                let band = BANDS.iter().position(|&e| x.hypot(y) < e).unwrap_or(BANDS.len() - 1);
                bands[band].pixels += 1;
                bands[band].pixels_on_free += usize::from(cell == FREE);
            }
        }
    }
    bands
}

fn print_bands(what: &str, bands: &[Band; 6], until: f32) {
    println!("{what}");
    println!("  band    in-view floor cells  known   free   | known scored  right  | occupied cells  on a foot or blocked | foot cells  occupied | free pixels  on free cell");
    let mut all = Band::default();
    for (b, name) in bands.iter().zip(BAND_NAMES).take_while(|_| true) {
        if b.floor == 0 && b.scored == 0 {
            continue;
        }
        all.add(b);
        println!(
            "  {name:<7} {:>19}  {:.3}  {:.3}  | {:>12}  {:.3}  | {:>14}  {:>19.3} | {:>10}  {:.3}    | {:>11}  {:.3}",
            b.floor,
            b.known(),
            b.floor_free as f64 / b.floor.max(1) as f64,
            b.scored,
            b.correct(),
            b.occupied,
            b.occupied_right as f64 / b.occupied.max(1) as f64,
            b.foot,
            b.foot_occupied as f64 / b.foot.max(1) as f64,
            b.pixels,
            b.pixels_on_free as f64 / b.pixels.max(1) as f64
        );
    }
    println!(
        "  all (< {until} m) {:>13}  {:.3}  {:.3}  | {:>12}  {:.3}  | {:>14}  {:>19.3} | {:>10}  {:.3}    | {:>11}  {:.3}",
        all.floor,
        all.known(),
        all.floor_free as f64 / all.floor.max(1) as f64,
        all.scored,
        all.correct(),
        all.occupied,
        all.occupied_right as f64 / all.occupied.max(1) as f64,
        all.foot,
        all.foot_occupied as f64 / all.foot.max(1) as f64,
        all.pixels,
        all.pixels_on_free as f64 / all.pixels.max(1) as f64
    );
}

/// Renders `seeds` scenes of `kind`, grids each through its known mount with its exact mask
/// (and exact depth when `with_depth`), and sums the bands.
fn run(kind: SceneKind, seeds: std::ops::Range<u64>, grid: &GridParams, with_depth: bool) -> ([Band; 6], Vec<(u64, Band)>) {
    let mut total = [Band::default(); 6];
    let mut per_scene = Vec::new();
    for seed in seeds {
        let params = SceneParams { seed, kind, ..SceneParams::default() };
        let s = render(&params);
        let mount = CameraMount { height_m: s.camera_height_m, pitch_down_deg: s.pitch_down_deg };
        let frame = GroundFrame::from_mount(&mount).expect("a camera above the floor");
        let depth: Option<&DepthMap> = with_depth.then_some(&s.depth_exact);
        let g = project_mask(&s.free, &s.intrinsics, &frame, depth, grid).expect("valid grid parameters");
        let bands = score(&s, &params, &g);
        let mut scene = Band::default();
        for (t, b) in total.iter_mut().zip(&bands) {
            t.add(b);
            scene.add(b);
        }
        per_scene.push((seed, scene));
    }
    (total, per_scene)
}

fn check(kind: SceneKind, with_depth: bool) {
    let grid = GridParams::default();
    let (bands, scenes) = run(kind, 0..10, &grid, with_depth);
    print_bands(
        &format!(
            "{kind:?} scenes, seeds 0..10, 640x480, known mount, exact mask{}, {} m x {} m grid at {} m:",
            if with_depth { " and exact depth" } else { ", no depth" },
            grid.length_m,
            grid.width_m,
            grid.resolution_m
        ),
        &bands,
        grid.length_m,
    );
    for (seed, b) in &scenes {
        println!("  seed {seed}: in-view floor known {:.3} ({} cells), known correct {:.3} ({} cells)", b.known(), b.floor, b.correct(), b.scored);
    }
    let mut all = Band::default();
    bands.iter().for_each(|b| all.add(b));
    assert!(all.floor > 10_000, "{kind:?}: only {} in-view floor cells scored", all.floor);
    assert!(all.known() >= 0.80, "{kind:?}: {:.3} of the in-view floor cells known", all.known());
    assert!(all.correct() >= 0.95, "{kind:?}: {:.3} of the known cells right", all.correct());
    // Walls' and obstacles' visible feet are occupied, and occupied cells lie on them.
    let feet = all.foot_occupied as f64 / all.foot.max(1) as f64;
    let on_feet = all.occupied_right as f64 / all.occupied.max(1) as f64;
    assert!(feet >= 0.8 && on_feet >= 0.8, "{kind:?}: feet occupied {feet:.3}, occupied cells on a foot {on_feet:.3}");
    // No band may be blind: every band with floor in view knows most of it.
    for (b, name) in bands.iter().zip(BAND_NAMES) {
        if b.floor >= 200 {
            assert!(b.known() >= 0.7, "{kind:?} {name}: {:.3} of {} in-view floor cells known", b.known(), b.floor);
        }
    }
}

#[test]
fn corridor_grid_sees_the_floor_with_depth() {
    check(SceneKind::Corridor, true);
}

#[test]
fn corridor_grid_sees_the_floor_without_depth() {
    check(SceneKind::Corridor, false);
}

#[test]
fn room_grid_sees_the_floor() {
    check(SceneKind::Room, true);
}

/// Out to a longer grid (8 m): the far bands still agree with the scenes' truth.
#[test]
fn corridor_grid_agrees_out_to_8_m() {
    let grid = GridParams { length_m: 8.0, ..GridParams::default() };
    let (bands, _) = run(SceneKind::Corridor, 0..10, &grid, true);
    print_bands("Corridor scenes, seeds 0..10, 8 m x 4 m grid, exact mask and depth:", &bands, grid.length_m);
    let far = bands[4];
    assert!(far.floor > 500, "{} in-view floor cells 5-8 m", far.floor);
    assert!(far.known() >= 0.8 && far.correct() >= 0.9, "5-8 m: known {:.3}, correct {:.3}", far.known(), far.correct());
}
