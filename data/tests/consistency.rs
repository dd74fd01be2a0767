//! The camera conventions, proven on the shipped sample: both cameras' depth,
//! unprojected (pixel centres, OpenCV pinhole, camera-to-world), describe the same
//! surfaces; and the skeleton's fingertips lie on the rendered gripper.

mod common;

use hdvpd_data::{Camera, Dataset, Episode};

const OVERHEAD: usize = 0;
const WRIST: usize = 1;

/// Depth of camera `cam` at continuous image position (x, y), interpolating inverse
/// depth bilinearly between the four nearest pixel centres (exact on planes). None
/// at invalid pixels and depth edges.
fn depth_at(depth: &[f32], w: usize, h: usize, x: f32, y: f32) -> Option<f32> {
    let (gx, gy) = (x - 0.5, y - 0.5);
    if gx < 0.0 || gy < 0.0 {
        return None;
    }
    let (i0, j0) = (gx.floor() as usize, gy.floor() as usize);
    if i0 + 1 >= w || j0 + 1 >= h {
        return None;
    }
    let (fx, fy) = (gx - i0 as f32, gy - j0 as f32);
    let d = [
        depth[j0 * w + i0],
        depth[j0 * w + i0 + 1],
        depth[(j0 + 1) * w + i0],
        depth[(j0 + 1) * w + i0 + 1],
    ];
    let (lo, hi) = d
        .iter()
        .fold((f32::MAX, 0f32), |(a, b), &v| (a.min(v), b.max(v)));
    if lo <= 0.0 || hi > 1.02 * lo {
        return None;
    }
    let inv = (1.0 - fy) * ((1.0 - fx) / d[0] + fx / d[1]) + fy * ((1.0 - fx) / d[2] + fx / d[3]);
    Some(1.0 / inv)
}

fn dist(a: [f32; 3], b: [f32; 3]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// A camera read with MuJoCo's axes (y up, looking down -z) instead of OpenCV's:
/// what a reader that forgot the conversion would use.
fn mujoco_axes(c: Camera) -> Camera {
    let mut m = c.cam_to_world;
    for row in m.iter_mut().take(3) {
        row[1] = -row[1];
        row[2] = -row[2];
    }
    Camera {
        k: c.k,
        cam_to_world: m,
    }
}

/// The inverse transform read as camera-to-world (world-to-camera mistaken for it).
fn inverted(c: Camera) -> Camera {
    let m = c.cam_to_world;
    let mut inv = [[0f32; 4]; 4];
    for i in 0..3 {
        for j in 0..3 {
            inv[i][j] = m[j][i];
        }
        inv[i][3] = -(0..3).map(|r| m[r][i] * m[r][3]).sum::<f32>();
    }
    inv[3][3] = 1.0;
    Camera {
        k: c.k,
        cam_to_world: inv,
    }
}

struct Agreement {
    compared: usize,
    within_5mm: usize,
    median_mm: f32,
}

/// Wrist points re-found in the overhead view: for every valid wrist pixel that
/// lands inside the overhead image away from depth edges, the world distance between
/// the wrist point and the overhead surface point on the same overhead ray.
fn cross_view(ep: &Episode, t: usize, convert: fn(Camera) -> Camera) -> Agreement {
    let (w, h) = (ep.width(), ep.height());
    let wrist = convert(ep.camera(t, WRIST).unwrap());
    let over = convert(ep.camera(t, OVERHEAD).unwrap());
    let dw = ep.depth_m(t, WRIST).unwrap();
    let dover = ep.depth_m(t, OVERHEAD).unwrap();
    let mut errs = Vec::new();
    for (i, &z) in dw.iter().enumerate() {
        if z <= 0.0 || z > 2.0 {
            continue;
        }
        let p = wrist.unproject(i % w, i / w, z);
        let Some((x, y, _)) = over.project(p) else {
            continue;
        };
        let Some(zo) = depth_at(&dover, w, h, x, y) else {
            continue;
        };
        errs.push(dist(p, over.unproject_continuous(x, y, zo)));
    }
    errs.sort_by(f32::total_cmp);
    Agreement {
        compared: errs.len(),
        within_5mm: errs.iter().filter(|&&e| e < 0.005).count(),
        median_mm: errs.get(errs.len() / 2).map_or(f32::NAN, |e| e * 1000.0),
    }
}

fn sample_episodes() -> Vec<Episode> {
    let ds = Dataset::open(&common::sample_dir()).unwrap();
    (0..ds.manifest().episodes.len())
        .map(|i| ds.episode(i).unwrap())
        .collect()
}

#[test]
fn both_cameras_see_the_same_surfaces_within_a_few_mm() {
    let mut total = (0usize, 0usize);
    for ep in sample_episodes() {
        for t in 0..ep.steps() {
            let a = cross_view(&ep, t, |c| c);
            eprintln!(
                "{} t={t}: {} compared, {:.0}% within 5 mm, median {:.2} mm",
                ep.meta().task,
                a.compared,
                100.0 * a.within_5mm as f32 / a.compared.max(1) as f32,
                a.median_mm
            );
            if a.compared >= 500 {
                // Where the views overlap, most wrist points lie on the overhead's surface
                // (the median is the mm rounding of depth plus sampling); the rest are
                // hidden from the overhead (under the palm, behind the arm).
                assert!(
                    a.median_mm < 2.0,
                    "{} step {t}: median {} mm",
                    ep.meta().task,
                    a.median_mm
                );
            }
            total.0 += a.compared;
            total.1 += a.within_5mm;
        }
    }
    assert!(total.0 > 20_000, "too little overlap to test: {}", total.0);
    assert!(
        total.1 * 10 >= total.0 * 7,
        "{} of {} within 5 mm",
        total.1,
        total.0
    );
}

#[test]
fn forgetting_the_mujoco_to_opencv_conversion_breaks_the_agreement() {
    // The check above can fail: with the camera axes left as MuJoCo's, the two
    // clouds no longer meet.
    let (mut compared, mut within) = (0usize, 0usize);
    for ep in sample_episodes() {
        for t in 0..ep.steps() {
            for convert in [mujoco_axes as fn(Camera) -> Camera, inverted] {
                let a = cross_view(&ep, t, convert);
                compared += a.compared;
                within += a.within_5mm;
            }
        }
    }
    let mut correct = 0usize;
    for ep in sample_episodes() {
        for t in 0..ep.steps() {
            correct += cross_view(&ep, t, |c| c).within_5mm;
        }
    }
    eprintln!("wrong conventions: {within} of {compared} within 5 mm; OpenCV axes: {correct}");
    assert!(correct > 20_000);
    assert!(
        within * 20 < correct,
        "{within} agree with wrong axes, {correct} with the right ones"
    );
}

struct TipStats {
    visible: usize,
    on_gripper: usize,
    see_through: usize,
}

fn fingertip_stats(convert: fn(Camera) -> Camera) -> TipStats {
    // Fingertip points (bottom-face centres of both fingers of both arms) projected into
    // each camera: where not hidden behind something nearer, a rendered robot pixel
    // within 2 pixels unprojects to within 1 cm of the point; and nothing is seen
    // through a fingertip. (The closed-tip point is left out: with the gripper open
    // it lies in the gap between the fingers.)
    let (mut in_frame, mut visible, mut on_gripper, mut see_through) = (0, 0, 0, 0);
    for ep in sample_episodes() {
        let robot = ep.meta().robot_id.unwrap();
        let (w, h) = (ep.width() as i64, ep.height() as i64);
        for t in 0..ep.steps() {
            let sk = ep.skeleton(t).unwrap();
            for c in 0..ep.cameras() {
                let cam = convert(ep.camera(t, c).unwrap());
                let depth = ep.depth_m(t, c).unwrap();
                let ids = ep.object_ids(t, c).unwrap().unwrap();
                for j in [9, 10, 22, 23] {
                    let Some((x, y, z)) = cam.project(sk[j]) else {
                        continue;
                    };
                    let (u, v) = (x.floor() as i64, y.floor() as i64);
                    if u < 2 || v < 2 || u >= w - 2 || v >= h - 2 || z < 0.05 {
                        continue;
                    }
                    in_frame += 1;
                    let (mut nearest, mut min_depth) = (f32::MAX, f32::MAX);
                    for dv in -2..=2 {
                        for du in -2..=2 {
                            let i = ((v + dv) * w + u + du) as usize;
                            let d = depth[i];
                            if d <= 0.0 {
                                continue;
                            }
                            min_depth = min_depth.min(d);
                            if ids[i] == robot {
                                let p = cam.unproject((u + du) as usize, (v + dv) as usize, d);
                                nearest = nearest.min(dist(p, sk[j]));
                            }
                        }
                    }
                    let centre = depth[(v * w + u) as usize];
                    if centre > 0.0 && centre < z - 0.015 {
                        continue; // hidden (e.g. under the palm, seen from above)
                    }
                    visible += 1;
                    if nearest < 0.01 {
                        on_gripper += 1;
                    }
                    if min_depth > z + 0.01 {
                        see_through += 1; // everything rendered there is behind the fingertip
                    }
                }
            }
        }
    }
    eprintln!(
        "fingertips: {in_frame} in frame, {visible} not hidden, {on_gripper} on the gripper, {see_through} see-through"
    );
    TipStats {
        visible,
        on_gripper,
        see_through,
    }
}

#[test]
fn skeleton_fingertips_lie_on_the_rendered_gripper() {
    let s = fingertip_stats(|c| c);
    assert!(s.visible >= 50, "{}", s.visible);
    assert!(
        s.on_gripper * 100 >= s.visible * 85,
        "{} of {}",
        s.on_gripper,
        s.visible
    );
    assert_eq!(s.see_through, 0);
}

#[test]
fn fingertip_check_fails_with_wrong_camera_conventions() {
    for convert in [mujoco_axes as fn(Camera) -> Camera, inverted] {
        let s = fingertip_stats(convert);
        assert!(
            s.on_gripper * 100 < s.visible.max(1) * 20,
            "{} of {}",
            s.on_gripper,
            s.visible
        );
    }
}
