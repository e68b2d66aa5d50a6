//! The answer's parts that come after the pose: the room it lies in.

use nalgebra::Point3;

use crate::store::keyframes::Space;

/// The room whose footprint contains the position and whose z range (with 0.3 m of slack)
/// holds it; the smallest such room when several do.
pub fn space_at<'a>(spaces: &'a [Space], position: &Point3<f64>) -> Option<&'a Space> {
    spaces
        .iter()
        .filter(|s| position.z >= s.z_min - 0.3 && position.z <= s.z_max + 0.3)
        .filter(|s| contains(&s.footprint, position.x, position.y))
        .min_by(|a, b| polygon_area(&a.footprint).total_cmp(&polygon_area(&b.footprint)))
}

fn contains(polygon: &[[f64; 2]], x: f64, y: f64) -> bool {
    let mut inside = false;
    let n = polygon.len();
    for i in 0..n {
        let [xi, yi] = polygon[i];
        let [xj, yj] = polygon[(i + n - 1) % n];
        if (yi > y) != (yj > y) && x < (xj - xi) * (y - yi) / (yj - yi) + xi {
            inside = !inside;
        }
    }
    inside
}

fn polygon_area(polygon: &[[f64; 2]]) -> f64 {
    let n = polygon.len();
    (0..n)
        .map(|i| {
            let [x0, y0] = polygon[i];
            let [x1, y1] = polygon[(i + 1) % n];
            x0 * y1 - x1 * y0
        })
        .sum::<f64>()
        .abs()
        / 2.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn point_in_room() {
        let square = vec![[0.0, 0.0], [4.0, 0.0], [4.0, 3.0], [0.0, 3.0]];
        assert!(contains(&square, 1.0, 1.0));
        assert!(!contains(&square, 5.0, 1.0));
        let l_shape = vec![
            [0.0, 0.0],
            [4.0, 0.0],
            [4.0, 1.0],
            [1.0, 1.0],
            [1.0, 3.0],
            [0.0, 3.0],
        ];
        assert!(contains(&l_shape, 0.5, 2.0));
        assert!(!contains(&l_shape, 2.0, 2.0));
        assert!((polygon_area(&l_shape) - 6.0).abs() < 1e-12);
    }
}
