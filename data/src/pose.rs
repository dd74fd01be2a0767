//! Object poses as the episode stores them (`object_poses`: position, then the unit
//! quaternion (w, x, y, z), world frame) and the rigid motion between two of them.

/// `v` rotated by the unit quaternion `q = (w, x, y, z)`.
pub fn rotate(q: [f32; 4], v: [f32; 3]) -> [f32; 3] {
    let [w, x, y, z] = q;
    // v + 2w(u × v) + 2u × (u × v), u = (x, y, z).
    let u = [x, y, z];
    let cross = |a: [f32; 3], b: [f32; 3]| {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    };
    let t = cross(u, v).map(|c| 2.0 * c);
    let ut = cross(u, t);
    std::array::from_fn(|i| v[i] + w * t[i] + ut[i])
}

/// Where the point `p`, attached to an object at pose `from`, is when the object is
/// at pose `to`: `p_to + R_to R_from^T (p − p_from)` (poses as `object_poses` stores
/// them).
pub fn move_with(from: [f32; 7], to: [f32; 7], p: [f32; 3]) -> [f32; 3] {
    let conj_from = [from[3], -from[4], -from[5], -from[6]];
    let local = rotate(conj_from, std::array::from_fn(|a| p[a] - from[a]));
    let world = rotate([to[3], to[4], to[5], to[6]], local);
    std::array::from_fn(|a| world[a] + to[a])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: [f32; 3], b: [f32; 3]) -> bool {
        (0..3).all(|i| (a[i] - b[i]).abs() < 1e-6)
    }

    #[test]
    fn quaternion_rotation_matches_the_rotation_matrix() {
        // 90° about z: (w, x, y, z) = (cos 45°, 0, 0, sin 45°) takes x to y.
        let h = std::f32::consts::FRAC_1_SQRT_2;
        assert!(close(
            rotate([h, 0.0, 0.0, h], [1.0, 0.0, 0.0]),
            [0.0, 1.0, 0.0]
        ));
        assert!(close(
            rotate([h, 0.0, 0.0, h], [0.0, 1.0, 0.5]),
            [-1.0, 0.0, 0.5]
        ));
        // 180° about x takes y to -y, z to -z.
        assert!(close(
            rotate([0.0, 1.0, 0.0, 0.0], [0.2, 1.0, 2.0]),
            [0.2, -1.0, -2.0]
        ));
        assert!(close(
            rotate([1.0, 0.0, 0.0, 0.0], [0.3, -0.4, 0.5]),
            [0.3, -0.4, 0.5]
        ));
    }

    #[test]
    fn a_point_moves_with_its_object() {
        let h = std::f32::consts::FRAC_1_SQRT_2;
        // From the origin, unrotated, to (1, 2, 0) turned 90° about z: a point 1 m
        // along x of the object ends 1 m along y of its new position.
        let from = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0];
        let to = [1.0, 2.0, 0.0, h, 0.0, 0.0, h];
        assert!(close(move_with(from, to, [1.0, 0.0, 0.0]), [1.0, 3.0, 0.0]));
        // And back: the inverse motion returns it.
        assert!(close(move_with(to, from, [1.0, 3.0, 0.0]), [1.0, 0.0, 0.0]));
        // The same pose moves nothing.
        assert!(close(move_with(to, to, [0.3, 0.2, 0.1]), [0.3, 0.2, 0.1]));
    }
}
