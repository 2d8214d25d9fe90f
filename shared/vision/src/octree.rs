//! ORB-SLAM2's `DistributeOctTree`: a quadtree over the candidate corners of one pyramid level,
//! split until it has at least `n` leaves (or cannot split further), keeping the strongest corner
//! of each leaf. The node list reproduces `std::list` with `push_front` and erase, so the leaves,
//! and therefore the selected corners and their order, are ORB-SLAM2's.
//!
//! Two deliberate differences, both deterministic fixes of undefined or address-dependent
//! behaviour: the number of initial columns is at least 1 (ORB-SLAM2 divides by zero for regions
//! more than twice as tall as wide, which ROIs can be), and nodes of equal size are split in
//! order of creation (ORB-SLAM2 sorts `(size, pointer)` pairs, i.e. by heap address).

use crate::fast::Corner;

#[derive(Clone, Debug)]
struct Node {
    ul: (i32, i32),
    ur: (i32, i32),
    bl: (i32, i32),
    br: (i32, i32),
    /// The node's corners: `arena[keys.0..keys.1]` (indices into the corner list, in the
    /// order ORB-SLAM2's `vKeys` holds them).
    keys: (u32, u32),
    no_more: bool,
    prev: usize,
    next: usize,
}

impl Node {
    fn n_keys(&self) -> usize {
        (self.keys.1 - self.keys.0) as usize
    }
}

const NIL: usize = usize::MAX;

struct NodeList {
    nodes: Vec<Node>,
    head: usize,
    tail: usize,
    len: usize,
}

impl NodeList {
    fn new() -> Self {
        Self {
            nodes: Vec::new(),
            head: NIL,
            tail: NIL,
            len: 0,
        }
    }

    fn push_back(&mut self, mut n: Node) -> usize {
        let id = self.nodes.len();
        n.prev = self.tail;
        n.next = NIL;
        if self.tail != NIL {
            self.nodes[self.tail].next = id;
        } else {
            self.head = id;
        }
        self.tail = id;
        self.nodes.push(n);
        self.len += 1;
        id
    }

    fn push_front(&mut self, mut n: Node) -> usize {
        let id = self.nodes.len();
        n.prev = NIL;
        n.next = self.head;
        if self.head != NIL {
            self.nodes[self.head].prev = id;
        } else {
            self.tail = id;
        }
        self.head = id;
        self.nodes.push(n);
        self.len += 1;
        id
    }

    /// Unlinks `id` and returns the next node.
    fn erase(&mut self, id: usize) -> usize {
        let (p, n) = (self.nodes[id].prev, self.nodes[id].next);
        if p != NIL {
            self.nodes[p].next = n;
        } else {
            self.head = n;
        }
        if n != NIL {
            self.nodes[n].prev = p;
        } else {
            self.tail = p;
        }
        self.len -= 1;
        n
    }
}

/// `ExtractorNode::DivideNode`: the four children, their corners appended to `arena` child by
/// child (each in the parent's order, as `push_back` into the children's `vKeys` leaves them).
fn divide(node: &Node, pts: &[(i32, i32)], arena: &mut Vec<u32>) -> [Node; 4] {
    let half_x = ((node.ur.0 - node.ul.0) as f32 / 2.0).ceil() as i32;
    let half_y = ((node.br.1 - node.ul.1) as f32 / 2.0).ceil() as i32;
    let mk = |ul, ur, bl, br| Node {
        ul,
        ur,
        bl,
        br,
        keys: (0, 0),
        no_more: false,
        prev: NIL,
        next: NIL,
    };
    let n1 = mk(
        node.ul,
        (node.ul.0 + half_x, node.ul.1),
        (node.ul.0, node.ul.1 + half_y),
        (node.ul.0 + half_x, node.ul.1 + half_y),
    );
    let n2 = mk(n1.ur, node.ur, n1.br, (node.ur.0, node.ul.1 + half_y));
    let n3 = mk(n1.bl, n1.br, node.bl, (n1.br.0, node.bl.1));
    let n4 = mk(n3.ur, n2.br, n3.br, node.br);
    let mut out = [n1, n2, n3, n4];
    let (mx, my) = (out[0].ur.0, out[0].br.1);
    let child = |k: u32| {
        let (x, y) = pts[k as usize];
        if x < mx {
            if y < my { 0 } else { 2 }
        } else if y < my {
            1
        } else {
            3
        }
    };
    let (s, e) = (node.keys.0 as usize, node.keys.1 as usize);
    let mut count = [0u32; 4];
    for i in s..e {
        count[child(arena[i])] += 1;
    }
    let base = arena.len() as u32;
    let mut fill = [base; 4];
    for c in 1..4 {
        fill[c] = fill[c - 1] + count[c - 1];
    }
    for c in 0..4 {
        out[c].keys = (fill[c], fill[c] + count[c]);
    }
    arena.resize(arena.len() + (e - s), 0);
    for i in s..e {
        let k = arena[i];
        let c = child(k);
        arena[fill[c] as usize] = k;
        fill[c] += 1;
    }
    for n in &mut out {
        if n.n_keys() == 1 {
            n.no_more = true;
        }
    }
    out
}

/// Distributes `corners` (coordinates in the level image) over the region
/// `[min_x, max_x) x [min_y, max_y)` into at least `n` quadtree leaves and returns the strongest
/// corner of each leaf, in ORB-SLAM2's leaf order.
pub fn distribute_octree(
    corners: &[Corner],
    min_x: i32,
    max_x: i32,
    min_y: i32,
    max_y: i32,
    n: usize,
) -> Vec<Corner> {
    if corners.is_empty() || n == 0 || max_x <= min_x || max_y <= min_y {
        return Vec::new();
    }
    // Coordinates relative to the region, as ORB-SLAM2 stores them.
    let pts: Vec<(i32, i32)> = corners
        .iter()
        .map(|c| (c.x as i32 - min_x, c.y as i32 - min_y))
        .collect();
    let w = (max_x - min_x) as f32;
    let h = (max_y - min_y) as f32;
    let n_ini = ((w / h).round() as i32).max(1);
    let hx = w / n_ini as f32;
    let mut list = NodeList::new();
    let mut ini_ids = Vec::with_capacity(n_ini as usize);
    for i in 0..n_ini {
        let ulx = (hx * i as f32) as i32;
        let urx = (hx * (i + 1) as f32) as i32;
        let node = Node {
            ul: (ulx, 0),
            ur: (urx, 0),
            bl: (ulx, max_y - min_y),
            br: (urx, max_y - min_y),
            keys: (0, 0),
            no_more: false,
            prev: NIL,
            next: NIL,
        };
        ini_ids.push(list.push_back(node));
    }
    // The initial nodes' corners, grouped node by node in corner order.
    let ini_of = |x: i32| ((x as f32 / hx) as usize).min(n_ini as usize - 1);
    let mut count = vec![0u32; n_ini as usize + 1];
    for &(x, _) in &pts {
        count[ini_of(x) + 1] += 1;
    }
    for i in 0..n_ini as usize {
        count[i + 1] += count[i];
        list.nodes[ini_ids[i]].keys = (count[i], count[i + 1]);
    }
    let mut arena = vec![0u32; pts.len()];
    let mut fill = count.clone();
    for (k, &(x, _)) in pts.iter().enumerate() {
        let i = ini_of(x);
        arena[fill[i] as usize] = k as u32;
        fill[i] += 1;
    }
    let mut it = list.head;
    while it != NIL {
        let len = list.nodes[it].n_keys();
        if len == 1 {
            list.nodes[it].no_more = true;
            it = list.nodes[it].next;
        } else if len == 0 {
            it = list.erase(it);
        } else {
            it = list.nodes[it].next;
        }
    }

    let mut finish = false;
    let mut to_expand: Vec<(usize, usize)> = Vec::new();
    while !finish {
        let prev_size = list.len;
        let mut it = list.head;
        let mut n_to_expand = 0usize;
        to_expand.clear();
        while it != NIL {
            if list.nodes[it].no_more {
                it = list.nodes[it].next;
                continue;
            }
            let children = divide(&list.nodes[it], &pts, &mut arena);
            for child in children {
                if child.n_keys() > 0 {
                    let size = child.n_keys();
                    let id = list.push_front(child);
                    if size > 1 {
                        n_to_expand += 1;
                        to_expand.push((size, id));
                    }
                }
            }
            it = list.erase(it);
        }
        if list.len >= n || list.len == prev_size {
            finish = true;
        } else if list.len + n_to_expand * 3 > n {
            while !finish {
                let prev_size = list.len;
                let mut prev_expand = std::mem::take(&mut to_expand);
                // (size, creation order): ties broken by creation order, not heap address.
                prev_expand.sort();
                for &(_, id) in prev_expand.iter().rev() {
                    let children = divide(&list.nodes[id], &pts, &mut arena);
                    for child in children {
                        if child.n_keys() > 0 {
                            let size = child.n_keys();
                            let cid = list.push_front(child);
                            if size > 1 {
                                to_expand.push((size, cid));
                            }
                        }
                    }
                    list.erase(id);
                    if list.len >= n {
                        break;
                    }
                }
                if list.len >= n || list.len == prev_size {
                    finish = true;
                }
            }
        }
    }

    let mut out = Vec::with_capacity(list.len);
    let mut it = list.head;
    while it != NIL {
        let (s, e) = list.nodes[it].keys;
        let keys = &arena[s as usize..e as usize];
        let mut best = keys[0] as usize;
        for &k in &keys[1..] {
            if corners[k as usize].score > corners[best].score {
                best = k as usize;
            }
        }
        out.push(corners[best]);
        it = list.nodes[it].next;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_all_when_budget_exceeds_candidates() {
        let corners: Vec<Corner> = (0..10)
            .map(|i| Corner {
                x: 20 + 13 * i,
                y: 20 + 7 * i,
                score: i as u8,
            })
            .collect();
        let out = distribute_octree(&corners, 16, 200, 16, 120, 100);
        assert_eq!(out.len(), 10);
    }

    #[test]
    fn spreads_over_the_region_and_keeps_the_strongest() {
        // Two dense clusters, one weak one strong in each; budget 2 keeps one per cluster.
        let mut corners = Vec::new();
        for (cx, cy) in [(30u32, 30u32), (170, 90)] {
            for dy in 0..4 {
                for dx in 0..4 {
                    let score = if dx == 2 && dy == 1 {
                        90
                    } else {
                        10 + dx as u8
                    };
                    corners.push(Corner {
                        x: cx + dx,
                        y: cy + dy,
                        score,
                    });
                }
            }
        }
        let out = distribute_octree(&corners, 16, 200, 16, 120, 2);
        assert_eq!(out.len(), 2);
        assert!(out.iter().all(|c| c.score == 90), "{out:?}");
    }

    #[test]
    fn tall_regions_do_not_divide_by_zero() {
        let corners = vec![
            Corner {
                x: 5,
                y: 5,
                score: 1,
            },
            Corner {
                x: 6,
                y: 90,
                score: 2,
            },
        ];
        let out = distribute_octree(&corners, 0, 10, 0, 100, 5);
        assert_eq!(out.len(), 2);
    }
}
