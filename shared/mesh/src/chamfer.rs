use kiddo::{ImmutableKdTree, SquaredEuclidean};

/// For each point of `from`, the squared distance to its nearest neighbour in `to`
/// (k-d tree). Empty `to` gives `f64::INFINITY` for every point.
pub fn nearest_sq_distances(from: &[[f64; 3]], to: &[[f64; 3]]) -> Vec<f64> {
    if to.is_empty() {
        return vec![f64::INFINITY; from.len()];
    }
    let tree: ImmutableKdTree<f64, 3> = match ImmutableKdTree::new_from_slice(to) {
        Ok(t) => t,
        Err(_) => {
            // Only fails for degenerate input (e.g. NaN coordinates): fall back to brute force.
            return from
                .iter()
                .map(|p| {
                    to.iter()
                        .map(|q| crate::dot(crate::sub(*p, *q), crate::sub(*p, *q)))
                        .fold(f64::INFINITY, f64::min)
                })
                .collect();
        }
    };
    from.iter()
        .map(|p| {
            tree.query(p)
                .nearest_one::<SquaredEuclidean<f64>>()
                .execute()
                .distance
        })
        .collect()
}

/// Unidirectional chamfer distance: mean over `from` of the squared distance to the nearest
/// point of `to`. Empty `from` gives 0; empty `to` gives infinity.
pub fn chamfer_unidirectional(from: &[[f64; 3]], to: &[[f64; 3]]) -> f64 {
    if from.is_empty() {
        return 0.0;
    }
    let d = nearest_sq_distances(from, to);
    d.iter().sum::<f64>() / d.len() as f64
}

/// The paper's bidirectional chamfer distance d_CD(S1, S2): mean squared nearest-neighbour
/// distance from `a` to `b` plus the same from `b` to `a` (a sum of the two means, not their
/// average).
pub fn chamfer_bidirectional(a: &[[f64; 3]], b: &[[f64; 3]]) -> f64 {
    chamfer_unidirectional(a, b) + chamfer_unidirectional(b, a)
}
