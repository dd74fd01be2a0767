//! Scene editing: moving the box's particles of an encoded sample episode moves the
//! box in the render and changes nothing far from it (shipped model, overhead view).
//! Also `hdvpd edit` end to end and its argument errors.

use std::path::{Path, PathBuf};
use std::process::Command;

use hdvpd_data::Episode;
use hdvpd_runtime::encode::{Camera, Depth, Encoder, Intrinsics, Observation};
use hdvpd_runtime::parallel::ThreadPool;
use hdvpd_runtime::plan::{apply_edit, select_by_object_id, Edit, IdView};
use hdvpd_runtime::render::{Renderer, DEFAULT_GRID_CELLS};
use hdvpd_runtime::Weights;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn camera(ep: &Episode, t: usize, c: usize) -> Camera {
    let cam = ep.camera(t, c).unwrap();
    Camera {
        width: ep.width(),
        height: ep.height(),
        intrinsics: Intrinsics::from_matrix(c, cam.k).unwrap(),
        camera_to_world: cam.cam_to_world,
    }
}

fn render(
    r: &mut Renderer,
    pool: &ThreadPool,
    cam: &Camera,
    x: &[[f32; 3]],
    f: &[f32],
) -> Vec<f32> {
    let mut rgb = vec![0f32; cam.width * cam.height * 3];
    let mut depth = vec![0f32; cam.width * cam.height];
    r.render(pool, cam, x, f, &mut rgb, &mut depth).unwrap();
    rgb
}

/// Pixel (column, row) of a world point, if in the image in front of the camera.
fn pixel(cam: &Camera, p: [f32; 3]) -> Option<(usize, usize)> {
    let ([u, v], z) = cam.project(p);
    (z > 0.0 && u >= 0.0 && v >= 0.0 && (u as usize) < cam.width && (v as usize) < cam.height)
        .then_some((u as usize, v as usize))
}

fn color_diff(a: &[f32], b: &[f32], i: usize, j: usize) -> f32 {
    (0..3)
        .map(|k| (a[3 * i + k] - b[3 * j + k]).abs())
        .sum::<f32>()
        / 3.0
}

#[test]
fn moving_the_box_particles_moves_the_box_and_nothing_else() {
    let w = Weights::load(&root().join("weights/mujoco-small-interlacer.safetensors")).unwrap();
    let c = w.config().clone();
    let ep = Episode::open(&root().join("data/sample/episodes/push_00000.safetensors")).unwrap();
    let (n, f) = (c.particles, c.feature_dim);
    let pool = ThreadPool::try_new(2).unwrap();
    let cams = ep.cameras();
    let depths: Vec<Vec<f32>> = (0..cams).map(|k| ep.depth_m(0, k).unwrap()).collect();
    let views: Vec<Camera> = (0..cams).map(|k| camera(&ep, 0, k)).collect();
    let obs: Vec<Observation> = (0..cams)
        .map(|k| Observation {
            camera: views[k],
            rgb: ep.rgb(0, k).unwrap(),
            depth: Depth::Meters(&depths[k]),
        })
        .collect();
    let mut enc = Encoder::try_new(&w, ep.height(), ep.width(), cams, n, 2).unwrap();
    let (mut x, mut fe) = (vec![[0f32; 3]; n], vec![0f32; n * f]);
    enc.encode(&pool, &obs, 0, &mut x, &mut fe).unwrap();
    // The box (object 0, id 1) by the evaluation-only ids.
    let id_views: Vec<IdView> = (0..cams)
        .map(|k| IdView {
            camera: views[k],
            ids: ep.object_ids(0, k).unwrap().unwrap(),
            depth_m: &depths[k],
        })
        .collect();
    let sel = select_by_object_id(&x, &id_views, 1, 0.015).unwrap();
    assert!(sel.len() >= 3, "{} box particles", sel.len());
    let shift = [0.0, 0.05, 0.0];
    let (mut x2, mut f2) = (x.clone(), fe.clone());
    apply_edit(&mut x2, &mut f2, f, &sel, &Edit::Translate(shift)).unwrap();

    let cam = views[0]; // the fixed overhead camera
    let mut r = Renderer::try_new(&w, n, 2, DEFAULT_GRID_CELLS).unwrap();
    let a = render(&mut r, &pool, &cam, &x, &fe);
    let b = render(&mut r, &pool, &cam, &x2, &f2);
    let (wd, h) = (cam.width, cam.height);
    // Near the box: within R pixels of a box particle's projection, before or after.
    const R: i64 = 10;
    let mut near = vec![false; wd * h];
    let (mut old_px, mut new_px) = (Vec::new(), Vec::new());
    for &i in &sel {
        for (p, list) in [(x[i as usize], &mut old_px), (x2[i as usize], &mut new_px)] {
            let Some((u, v)) = pixel(&cam, p) else {
                continue;
            };
            list.push(v * wd + u);
            for dv in -R..=R {
                for du in -R..=R {
                    let (uu, vv) = (u as i64 + du, v as i64 + dv);
                    if uu >= 0 && vv >= 0 && (uu as usize) < wd && (vv as usize) < h {
                        near[vv as usize * wd + uu as usize] = true;
                    }
                }
            }
        }
    }
    assert!(!old_px.is_empty() && old_px.len() == new_px.len());
    let changed: Vec<usize> = (0..wd * h)
        .filter(|&i| color_diff(&a, &b, i, i) > 8.0 / 255.0)
        .collect();
    let inside = changed.iter().filter(|&&i| near[i]).count();
    let outside = changed.len() - inside;
    let far_pixels = near.iter().filter(|&&v| !v).count();
    eprintln!(
        "{} box particles; changed pixels: {inside} near the box, {outside} of {far_pixels} far from it",
        sel.len()
    );
    // Something changed, and (nearly) all of it near the box: at most 0.5 % of the
    // far pixels (the renderer's k nearest neighbours can reach a little further).
    assert!(inside >= 20, "only {inside} changed pixels near the box");
    assert!(
        (outside as f64) <= 0.005 * far_pixels as f64,
        "{outside} changed pixels far from the box (of {far_pixels}); {inside} near it"
    );
    // The box moved: at its new pixels the edited render looks like the original
    // render at its old pixels, more than like what the original showed there.
    let moved: f32 = old_px
        .iter()
        .zip(&new_px)
        .map(|(&o, &nw)| color_diff(&b, &a, nw, o))
        .sum();
    let stayed: f32 = new_px.iter().map(|&nw| color_diff(&b, &a, nw, nw)).sum();
    eprintln!(
        "box colour moved: {moved:.2} vs stayed {stayed:.2} (sum of mean |Δrgb| over box pixels)"
    );
    assert!(
        moved < stayed,
        "edited box pixels differ from the original box by {moved}, from the old background by {stayed}"
    );
}

fn hdvpd() -> Command {
    Command::new(env!("CARGO_BIN_EXE_hdvpd"))
}

fn edit(out: &Path, extra: &[&str]) -> Command {
    let mut c = hdvpd();
    c.arg("edit")
        .arg("--weights")
        .arg(root().join("weights/mujoco-small-interlacer.safetensors"))
        .arg("--episode")
        .arg(root().join("data/sample/episodes/push_00000.safetensors"))
        .arg("--output")
        .arg(out)
        .args(extra);
    c
}

#[test]
fn edit_command_writes_outputs_and_rejects_bad_edits() {
    let d = std::env::temp_dir().join(format!("hdvpd-edit-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    let out = d.join("dup");
    let o = edit(
        &out,
        &[
            "--object",
            "box",
            "--duplicate",
            "0,0.1,0",
            "--horizon",
            "2",
        ],
    )
    .output()
    .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("edit.json")).unwrap()).unwrap();
    let sel = j["selection"]["particles"].as_u64().unwrap();
    assert_eq!(
        j["particles"]["after"].as_u64().unwrap(),
        j["particles"]["before"].as_u64().unwrap() + sel
    );
    for p in [
        "edit.png",
        "original.ply",
        "edited.ply",
        "rolled_original.ply",
        "rolled_edited.ply",
    ] {
        assert!(out.join(p).is_file(), "{p}");
    }
    let bad = d.join("bad");
    for (args, needle) in [
        (vec!["--object", "box"], "exactly one of"),
        (vec!["--object", "unicorn", "--delete"], "no object named"),
        (vec!["--translate", "0,1,0"], "--object"),
        (vec!["--object", "box", "--translate", "0,1"], "3 numbers"),
        (
            vec!["--object", "box", "--delete", "--step", "99"],
            "--step",
        ),
        (
            vec!["--object", "box", "--delete", "--horizon", "50"],
            "--horizon",
        ),
    ] {
        let o = edit(&bad, &args).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{args:?}: {err}");
        assert!(
            err.contains(needle),
            "{args:?}: expected `{needle}` in {err}"
        );
    }
    assert!(!bad.exists());
    let _ = std::fs::remove_dir_all(&d);
}
