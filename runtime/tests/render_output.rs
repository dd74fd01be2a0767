//! PNG and PLY output: round trips, depth colour map, image grids, typed errors.

use hdvpd_runtime::render::{write_ply, RgbImage};
use hdvpd_runtime::Error;

fn tmp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("hdvpd-render-output-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d.join(name)
}

#[test]
fn png_round_trip_grid_and_depth_map() {
    let (w, h) = (5, 3);
    let rgb: Vec<f32> = (0..w * h * 3).map(|i| (i % 7) as f32 / 6.0).collect();
    let img = RgbImage::from_f32(w, h, &rgb).unwrap();
    assert_eq!(img.data[1], (1.0f32 / 6.0 * 255.0 + 0.5) as u8);
    let p = tmp("a.png");
    img.write_png(&p).unwrap();
    let back = RgbImage::read_png(&p).unwrap();
    assert_eq!(back, img);
    assert_eq!(
        back.to_f32(),
        rgb.iter()
            .map(|&v| (v * 255.0 + 0.5).floor() / 255.0)
            .collect::<Vec<f32>>()
    );
    // Depth: 0 (no hit) is white, near and far ends differ, values clamp.
    let d = RgbImage::from_depth(4, 1, &[0.0, 0.1, 2.0, 9.0], 0.1, 2.0);
    assert_eq!(&d.data[0..3], &[255, 255, 255]);
    assert_ne!(&d.data[3..6], &d.data[6..9]);
    assert_eq!(&d.data[6..9], &d.data[9..12]);
    // Grid: 2 rows, 2 and 1 images, 2-pixel white gutters.
    let g = RgbImage::grid(&[vec![&img, &img], vec![&img]]).unwrap();
    assert_eq!((g.width, g.height), (2 * w + 2, 2 * h + 2));
    assert_eq!(&g.data[..w * 3], &img.data[..w * 3]);
    assert_eq!(&g.data[w * 3..w * 3 + 6], &[255; 6]);
    let other = RgbImage::from_f32(1, 1, &[0.0; 3]).unwrap();
    assert!(RgbImage::grid(&[vec![&img, &other]]).is_err());
    assert!(RgbImage::grid(&[]).is_err());
    assert!(RgbImage::from_f32(2, 2, &[0.0; 3]).is_err());
}

#[test]
fn ply_has_header_properties_and_rows() {
    let x = [[0.0f32, 1.0, 2.0], [3.0, 4.0, 5.5]];
    let f = [0.5f32, -1.0, 2.0, 0.25];
    let p = tmp("s.ply");
    write_ply(&p, &x, &f, 2, Some(&[1, 2, 3, 4, 5, 6])).unwrap();
    let text = std::fs::read_to_string(&p).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines[3], "element vertex 2");
    assert!(lines.contains(&"property float f1") && lines.contains(&"property uchar blue"));
    let end = lines.iter().position(|l| *l == "end_header").unwrap();
    assert_eq!(lines[end + 1], "0 1 2 0.5 -1 1 2 3");
    assert_eq!(lines[end + 2], "3 4 5.5 2 0.25 4 5 6");
    assert_eq!(lines.len(), end + 3);
    // Wrong feature or colour lengths, unwritable path: typed errors.
    assert!(matches!(
        write_ply(&p, &x, &f[..3], 2, None),
        Err(Error::Input(_))
    ));
    assert!(matches!(
        write_ply(&p, &x, &f, 2, Some(&[0; 5])),
        Err(Error::Input(_))
    ));
    let e = write_ply(
        std::path::Path::new("/nonexistent/dir/s.ply"),
        &x,
        &f,
        2,
        None,
    );
    assert!(matches!(e, Err(Error::Output { .. })));
    assert!(matches!(
        RgbImage::read_png(&tmp("missing.png")),
        Err(Error::Read { .. })
    ));
}
