//! The reader on the shipped sample (no Python needed), and its typed errors on
//! files broken on purpose.

mod common;

use common::{read_parts, sample_dir, scratch_dir, Owned};
use hdvpd_data::{DataError, Dataset, DepthStorage, Episode, SnippetSpec};

fn first_episode_path() -> std::path::PathBuf {
    let ds = Dataset::open(&sample_dir()).unwrap();
    sample_dir().join(&ds.manifest().episodes[0].file)
}

#[test]
fn sample_episodes_open_with_consistent_dimensions() {
    let ds = Dataset::open(&sample_dir()).unwrap();
    let m = ds.manifest();
    assert!(m.episodes.len() >= 4);
    for (i, entry) in m.episodes.iter().enumerate() {
        let ep = ds.episode(i).unwrap();
        assert_eq!(ep.meta().task, entry.task);
        assert_eq!((ep.cameras(), ep.height(), ep.width()), (2, 120, 160));
        assert_eq!(ep.depth_storage(), DepthStorage::U16Millimetres);
        assert!(ep.steps() >= 8);
        let rgb = ep.rgb(0, 0).unwrap();
        assert_eq!(rgb.len(), 120 * 160 * 3);
        assert!(rgb.iter().any(|&v| v != rgb[0]), "constant image");
        let depth = ep.depth_m(ep.steps() - 1, 1).unwrap();
        let valid: Vec<f32> = depth.iter().copied().filter(|&d| d > 0.0).collect();
        assert!(valid.len() > depth.len() / 2);
        assert!(valid.iter().all(|&d| (0.02..10.0).contains(&d)));
        let k = ep.intrinsics(0).unwrap();
        assert_eq!((k[0][2], k[1][2]), (80.0, 60.0));
        // The overhead camera is fixed; the wrist camera moves with the left arm.
        assert_eq!(
            ep.extrinsic(0, 0).unwrap(),
            ep.extrinsic(ep.steps() - 1, 0).unwrap()
        );
        let sk = ep.skeleton(0).unwrap();
        assert!(sk.iter().all(|p| p.iter().all(|v| v.is_finite())));
        let (shape, q) = ep.joint_positions(0).unwrap().unwrap();
        assert_eq!(shape, vec![2, 7]);
        assert_eq!(q.len(), 14);
        assert_eq!(ep.gripper_opening(0).unwrap().unwrap().len(), 2);
        let poses = ep.object_poses(0).unwrap().unwrap();
        assert_eq!(poses.len(), ep.meta().objects.len());
        let ids = ep.object_ids(0, 0).unwrap().unwrap();
        assert!(
            ids.contains(&1),
            "the box is visible from the overhead camera"
        );
    }
}

#[test]
fn accessors_reject_out_of_range_steps_and_cameras() {
    let ep = Episode::open(&first_episode_path()).unwrap();
    let t = ep.steps();
    assert!(matches!(
        ep.rgb(t, 0),
        Err(DataError::OutOfRange { what: "step", .. })
    ));
    assert!(matches!(
        ep.depth_m(0, 2),
        Err(DataError::OutOfRange { what: "camera", .. })
    ));
    assert!(matches!(ep.skeleton(t), Err(DataError::OutOfRange { .. })));
    let mut short = vec![0f32; 10];
    assert!(ep.depth_m_into(0, 0, &mut short).is_err());
}

#[test]
fn outcomes_say_what_happened() {
    let ds = Dataset::open(&sample_dir()).unwrap();
    for (i, e) in ds.manifest().episodes.iter().enumerate() {
        let ep = ds.episode(i).unwrap();
        let poses0 = ep.object_poses(0).unwrap().unwrap();
        let poses1 = ep.object_poses(ep.steps() - 1).unwrap().unwrap();
        let moved_y = poses1[0][1] - poses0[0][1];
        let lift = poses1[1][2] - poses0[1][2];
        let o = &e.outcome;
        assert!((o["box_displacement"][1].as_f64().unwrap() - moved_y as f64).abs() < 1e-5);
        assert!((o["can_lift_height"].as_f64().unwrap() - lift as f64).abs() < 1e-5);
        if e.task == "grasp" {
            assert_eq!(o["success"].as_bool().unwrap(), lift >= 0.05);
        }
    }
}

#[test]
fn planning_set_candidates_share_their_initial_scene_and_differ_in_outcome() {
    let ds = Dataset::open(&sample_dir()).unwrap();
    let ps = &ds.manifest().planning_sets[0];
    assert_eq!(ps.family, "grasp");
    assert_eq!(ps.candidates.len(), 7);
    let eps: Vec<Episode> = ps
        .candidates
        .iter()
        .map(|f| ds.open_file(f).unwrap())
        .collect();
    for ep in &eps[1..] {
        for c in 0..2 {
            assert_eq!(ep.rgb(0, c).unwrap(), eps[0].rgb(0, c).unwrap());
        }
        assert_eq!(ep.skeleton(0).unwrap(), eps[0].skeleton(0).unwrap());
    }
    let offsets: Vec<f64> = ps
        .plans
        .iter()
        .map(|p| p["offset"].as_f64().unwrap())
        .collect();
    let expected: Vec<f64> = (0..7).map(|i| i as f64 * 0.005).collect();
    for (a, b) in offsets.iter().zip(&expected) {
        assert!((a - b).abs() < 1e-9);
    }
    let success: Vec<bool> = ps
        .outcomes
        .iter()
        .map(|o| o["success"].as_bool().unwrap())
        .collect();
    assert!(success[0], "the centred grasp lifts the can");
    assert!(!success[6], "a 30 mm offset misses");
}

#[test]
fn snippets_are_windows_of_the_requested_length_and_stride() {
    let ds = Dataset::open(&sample_dir()).unwrap();
    let steps = ds.manifest().episodes[0].steps;
    assert_eq!(steps, 10);
    let s = SnippetSpec::default();
    assert_eq!(s.starts(10).collect::<Vec<_>>(), vec![0, 1, 2]);
    assert_eq!(
        SnippetSpec::new(8, 2)
            .unwrap()
            .starts(10)
            .collect::<Vec<_>>(),
        vec![0, 2]
    );
    assert_eq!(SnippetSpec::new(11, 1).unwrap().starts(10).count(), 0);
    assert_eq!(
        SnippetSpec::new(10, 5)
            .unwrap()
            .starts(10)
            .collect::<Vec<_>>(),
        vec![0]
    );
    assert!(SnippetSpec::new(0, 1).is_err() && SnippetSpec::new(8, 0).is_err());
    let train = ds.split("train").unwrap();
    let snippets = ds.snippets("train", s).unwrap();
    assert_eq!(snippets.len(), train.len() * 3);
    for sn in &snippets {
        let ep = ds.episode(sn.episode).unwrap();
        assert!(sn.steps().end <= ep.steps());
    }
    assert!(matches!(ds.split("nope"), Err(DataError::Manifest { .. })));
}

#[test]
fn rewritten_episode_with_f32_depth_reads_the_same_metres() {
    let src = first_episode_path();
    let dir = scratch_dir("f32");
    let dst = dir.join("ep.safetensors");
    read_parts(&src).write(&dst);
    let a = Episode::open(&src).unwrap();
    let b = Episode::open(&dst).unwrap();
    assert_eq!(b.depth_storage(), DepthStorage::F32Metres);
    for t in [0, a.steps() - 1] {
        for c in 0..2 {
            let (da, db) = (a.depth_m(t, c).unwrap(), b.depth_m(t, c).unwrap());
            assert!(da.iter().zip(&db).all(|(x, y)| (x - y).abs() < 1e-6));
            assert_eq!(a.rgb(t, c).unwrap(), b.rgb(t, c).unwrap());
        }
    }
    std::fs::remove_dir_all(dir).ok();
}

fn broken(name: &str, edit: impl FnOnce(&mut common::EpisodeParts)) -> DataError {
    let dir = scratch_dir(name);
    let dst = dir.join("ep.safetensors");
    let mut parts = read_parts(&first_episode_path());
    edit(&mut parts);
    parts.write(&dst);
    let err = Episode::open(&dst)
        .err()
        .expect("a broken file must not open");
    std::fs::remove_dir_all(dir).ok();
    err
}

#[test]
fn missing_tensor_is_named() {
    let e = broken("missing", |p| p.remove("skeleton"));
    assert!(
        matches!(
            e,
            DataError::MissingTensor {
                name: "skeleton",
                ..
            }
        ),
        "{e}"
    );
    assert!(e.to_string().contains("skeleton"));
}

#[test]
fn shape_disagreeing_with_rgb_is_reported() {
    let e = broken("shape", |p| {
        let (shape, data) = p.get_mut("skeleton");
        shape[0] -= 1; // one step fewer than the images
        if let Owned::F32(v) = data {
            v.truncate(v.len() - 26 * 3);
        }
    });
    assert!(
        matches!(&e, DataError::Shape { name, .. } if name == "skeleton"),
        "{e}"
    );
}

#[test]
fn wrong_dtype_is_reported() {
    let e = broken("dtype", |p| {
        let (_, data) = p.get_mut("skeleton");
        if let Owned::F32(v) = data {
            *data = Owned::U8(vec![0; v.len() * 4]);
        }
        let (shape, _) = p.get_mut("skeleton");
        shape[2] = 12;
    });
    assert!(matches!(e, DataError::Dtype { .. }), "{e}");
}

#[test]
fn bad_metadata_is_reported() {
    let e = broken("cams", |p| {
        p.meta["cameras"] = serde_json::json!(["overhead"])
    });
    assert!(matches!(e, DataError::Metadata { .. }), "{e}");
    let e = broken("dt", |p| p.meta["dt"] = serde_json::json!(-1.0));
    assert!(matches!(e, DataError::Metadata { .. }), "{e}");
    let e = broken("version", |p| {
        p.meta["format_version"] = serde_json::json!(99)
    });
    assert!(matches!(e, DataError::Metadata { .. }), "{e}");
    let e = broken("objects", |p| {
        p.meta["objects"] = serde_json::json!(["box"])
    });
    assert!(
        matches!(&e, DataError::Shape { name, .. } if name == "object_poses"),
        "{e}"
    );

    let dir = scratch_dir("json");
    let dst = dir.join("ep.safetensors");
    read_parts(&first_episode_path()).write_raw(&dst, "{not json");
    let e = Episode::open(&dst).err().unwrap();
    assert!(matches!(e, DataError::Metadata { .. }), "{e}");
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn non_rigid_extrinsics_are_rejected() {
    let e = broken("rigid", |p| {
        let (_, data) = p.get_mut("extrinsics");
        if let Owned::F32(v) = data {
            v[0] += 0.5; // shear the first camera's rotation
        }
    });
    assert!(
        matches!(&e, DataError::Invalid { name, .. } if name == "extrinsics"),
        "{e}"
    );
}

#[test]
fn not_a_safetensors_file_is_corrupt() {
    let dir = scratch_dir("corrupt");
    let dst = dir.join("ep.safetensors");
    std::fs::write(&dst, b"definitely not safetensors").unwrap();
    assert!(matches!(
        Episode::open(&dst),
        Err(DataError::Corrupt { .. })
    ));
    assert!(matches!(
        Episode::open(&dir.join("absent.safetensors")),
        Err(DataError::Io { .. })
    ));
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn manifest_errors_are_reported() {
    let dir = scratch_dir("manifest");
    let write = |text: &str| std::fs::write(dir.join("manifest.json"), text).unwrap();
    let text = std::fs::read_to_string(sample_dir().join("manifest.json")).unwrap();
    let mut good: serde_json::Value = serde_json::from_str(&text).unwrap();
    // Files are missing in the scratch folder.
    write(&good.to_string());
    let e = Dataset::open(&dir).err().unwrap();
    assert!(e.to_string().contains("does not exist"), "{e}");
    good["splits"]["train"] = serde_json::json!(["episodes/unknown.safetensors"]);
    write(&good.to_string());
    let e = Dataset::open(&dir).err().unwrap();
    assert!(e.to_string().contains("not in `episodes`"), "{e}");
    write("[1, 2");
    assert!(matches!(
        Dataset::open(&dir),
        Err(DataError::Manifest { .. })
    ));
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn episodes_and_datasets_can_be_shared_across_threads() {
    fn assert_send_sync<T: Send + Sync>() {}
    assert_send_sync::<Episode>();
    assert_send_sync::<Dataset>();
}

#[test]
fn unprojected_cloud_has_one_point_per_valid_pixel_and_lies_near_the_table() {
    let ep = Episode::open(&first_episode_path()).unwrap();
    let depth = ep.depth_m(0, 0).unwrap();
    let cloud = ep.unproject(0, 0, 2.0).unwrap();
    let valid = depth.iter().filter(|&&d| d > 0.0 && d <= 2.0).count();
    assert_eq!(cloud.len(), valid);
    // Pixels labelled as background (mat/table) within the mat area lie at z ~ 0.
    let ids = ep.object_ids(0, 0).unwrap().unwrap();
    let on_mat: Vec<f32> = cloud
        .iter()
        .filter(|(i, p)| {
            ids[*i] == 0 && (0.05..0.55).contains(&p[0]) && (0.05..0.75).contains(&p[1])
        })
        .map(|(_, p)| p[2])
        .collect();
    assert!(on_mat.len() > 1000);
    assert!(
        on_mat.iter().all(|z| z.abs() < 0.004),
        "mat points off the z = 0 plane"
    );
}

#[test]
fn metadata_sizes_must_agree_with_the_tensors() {
    let e = broken("meta-width", |p| p.meta["width"] = serde_json::json!(161));
    assert!(
        matches!(&e, DataError::Metadata { reason, .. } if reason.contains("width 161")),
        "{e}"
    );
    let e = broken("meta-height", |p| {
        p.meta["height"] = serde_json::json!("120")
    });
    assert!(matches!(e, DataError::Metadata { .. }), "{e}");
}

#[test]
fn image_sides_must_be_multiples_of_8() {
    // Crop every per-pixel tensor by 4 columns: W = 156 is not a multiple of 8.
    let e = broken("width156", |p| {
        for name in ["rgb", "depth", "object_ids"] {
            let Some(t) = p.tensors.iter_mut().find(|(n, _, _)| n == name) else {
                continue;
            };
            let w = t.1[3];
            let inner: usize = t.1[4..].iter().product();
            let rows = t.1[..3].iter().product::<usize>();
            fn keep<T: Copy>(v: &mut Vec<T>, rows: usize, w: usize, inner: usize) {
                let old = std::mem::take(v);
                for r in 0..rows {
                    v.extend_from_slice(&old[r * w * inner..(r * w + w - 4) * inner]);
                }
            }
            match &mut t.2 {
                Owned::U8(v) => keep(v, rows, w, inner),
                Owned::F32(v) => keep(v, rows, w, inner),
            }
            t.1[3] = w - 4;
        }
        p.meta.as_object_mut().unwrap().remove("width");
    });
    assert!(
        matches!(&e, DataError::Shape { name, expected, .. } if name == "rgb" && expected.contains("multiples of 8")),
        "{e}"
    );
}

#[test]
fn skewed_intrinsics_are_rejected() {
    let e = broken("skew", |p| {
        if let (_, Owned::F32(k)) = p.get_mut("intrinsics") {
            k[1] = 0.5; // K[0][1]
        }
    });
    assert!(
        matches!(&e, DataError::Invalid { name, .. } if name == "intrinsics"),
        "{e}"
    );
}
