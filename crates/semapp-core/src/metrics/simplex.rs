//! Primal network simplex for uncapacitated minimum-cost flow with exact
//! integer data.
//!
//! The spanning-tree representation (parent, pred, pred_dir, thread,
//! rev_thread, succ_num, last_succ) and the block-search pivot rule follow
//! the design of LEMON's `NetworkSimplex` (P. Kovács, "Minimum-cost flow
//! algorithms: an experimental evaluation", Optimization Methods and
//! Software, 2015), specialised here to arcs without upper capacities, which
//! is all the EMD needs and removes the arc-state array from the pricing
//! loop. The start is LEMON's: an artificial root joined to every node by an
//! artificial arc (big-M cost for demand nodes), giving a strongly feasible
//! tree; the leaving-arc tie rule keeps it strongly feasible, which prevents
//! cycling under the heavy degeneracy of grid transport problems.
//!
//! Supplies and flows are `i64`, costs and potentials `i64`, and the total
//! cost is accumulated in `i128`, so every step is exact.

/// Marks "no node / no arc" in the tree arrays (the parent of the root).
const NONE: usize = usize::MAX;
/// The tree arc `pred[u]` goes from `u` up to its parent.
const DIR_UP: i64 = 1;
/// The tree arc `pred[u]` goes from the parent down to `u`.
const DIR_DOWN: i64 = -1;

/// Why a flow problem could not be solved.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum SimplexError {
    /// Supplies do not sum to zero.
    Unbalanced,
    /// Node count or costs exceed the integer ranges used.
    TooLarge,
    /// Demand cannot be met (the graph is disconnected between supply and demand).
    Infeasible,
    /// A negative-cost cycle with unlimited capacity exists (cannot happen
    /// with non-negative costs; kept as a guard).
    Unbounded,
    /// An arc has a negative cost, which this solver does not support.
    NegativeCost,
}

/// A min-cost flow problem: node supplies (positive = source, negative =
/// sink) and arcs with non-negative integer costs and no capacity limit.
#[derive(Debug, Clone)]
pub(super) struct FlowProblem {
    supply: Vec<i64>,
    source: Vec<u32>,
    target: Vec<u32>,
    cost: Vec<i64>,
}

/// An optimal flow with the dual potentials that certify its optimality:
/// `cost[e] + potential[source] - potential[target] >= 0` for every arc, with
/// equality where the flow is positive.
#[derive(Debug, Clone)]
pub(super) struct FlowSolution {
    /// Flow on each arc, in the order the arcs were added.
    pub(super) flow: Vec<i64>,
    /// Node potentials (duals).
    #[cfg_attr(not(test), allow(dead_code))]
    pub(super) potential: Vec<i64>,
    /// `sum flow[e] * cost[e]`.
    pub(super) total_cost: i128,
    /// Number of simplex pivots, for diagnostics.
    #[allow(dead_code)]
    pub(super) pivots: u64,
}

impl FlowProblem {
    /// A problem on `supply.len()` nodes with room reserved for `arcs` arcs.
    pub(super) fn new(supply: Vec<i64>, arcs: usize) -> Self {
        FlowProblem {
            supply,
            source: Vec::with_capacity(arcs),
            target: Vec::with_capacity(arcs),
            cost: Vec::with_capacity(arcs),
        }
    }

    /// Adds the arc `from -> to` with a non-negative cost. Node indices must
    /// be below the node count.
    pub(super) fn add_arc(&mut self, from: usize, to: usize, cost: i64) {
        debug_assert!(from < self.supply.len() && to < self.supply.len());
        // Node counts are checked against u32 in `solve`; indices beyond it
        // are caught there as well.
        self.source.push(u32::try_from(from).unwrap_or(u32::MAX));
        self.target.push(u32::try_from(to).unwrap_or(u32::MAX));
        self.cost.push(cost);
    }

    /// Number of arcs added so far.
    #[cfg(test)]
    pub(super) fn arc_count(&self) -> usize {
        self.source.len()
    }

    /// Endpoints of arc `e`.
    #[cfg(test)]
    pub(super) fn arc(&self, e: usize) -> (usize, usize) {
        (self.source[e] as usize, self.target[e] as usize)
    }

    /// Cost of arc `e`.
    #[cfg(test)]
    pub(super) fn cost(&self, e: usize) -> i64 {
        self.cost[e]
    }

    /// Supply of node `u`.
    #[cfg(test)]
    pub(super) fn supply(&self, u: usize) -> i64 {
        self.supply[u]
    }

    /// Number of nodes.
    #[cfg(test)]
    pub(super) fn node_count(&self) -> usize {
        self.supply.len()
    }

    /// Solves the problem to optimality.
    pub(super) fn solve(&self) -> Result<FlowSolution, SimplexError> {
        let mut solver = Solver::new(self)?;
        solver.run()?;
        Ok(solver.into_solution(self))
    }
}

/// A fixed pseudo-random permutation of `0..m` (Fisher–Yates with a
/// xorshift generator and a constant seed, so results are reproducible).
///
/// Arcs are priced in this order rather than in construction order. On grid
/// graphs consecutive arcs join neighbouring cells, so a block of the block
/// search would only see one small patch of the map; scattered arcs let each
/// block sample the whole map. On 100 x 200 maps this cut the pivots by
/// 10-40 % and the run time by up to 3x.
fn scatter_order(m: usize) -> Vec<u32> {
    let mut order: Vec<u32> = (0..m as u32).collect();
    let mut state = 0x9E37_79B9_7F4A_7C15u64;
    for i in (1..m).rev() {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        let j = (state % (i as u64 + 1)) as usize;
        order.swap(i, j);
    }
    order
}

struct Solver {
    /// Real node count; node `n` is the artificial root.
    n: usize,
    /// Real arc count; arcs `m..m + n` are the artificial ones.
    m: usize,
    /// Internal position -> index of the arc in the problem.
    order: Vec<u32>,
    source: Vec<u32>,
    target: Vec<u32>,
    cost: Vec<i64>,
    flow: Vec<i64>,
    pi: Vec<i64>,
    parent: Vec<usize>,
    pred: Vec<usize>,
    pred_dir: Vec<i64>,
    thread: Vec<usize>,
    rev_thread: Vec<usize>,
    succ_num: Vec<usize>,
    last_succ: Vec<usize>,
    dirty_revs: Vec<usize>,
    // State of the current pivot.
    in_arc: usize,
    join: usize,
    u_in: usize,
    v_in: usize,
    u_out: usize,
    delta: i64,
    // Block-search pivot rule.
    next_arc: usize,
    block_size: usize,
    pivots: u64,
}

impl Solver {
    fn new(problem: &FlowProblem) -> Result<Self, SimplexError> {
        let n = problem.supply.len();
        let m = problem.source.len();
        if n >= u32::MAX as usize || m > u32::MAX as usize {
            return Err(SimplexError::TooLarge);
        }
        if problem
            .source
            .iter()
            .chain(&problem.target)
            .any(|&u| u as usize >= n)
        {
            return Err(SimplexError::TooLarge);
        }
        let sum: i128 = problem.supply.iter().map(|&s| i128::from(s)).sum();
        if sum != 0 {
            return Err(SimplexError::Unbalanced);
        }
        // Big-M for the artificial arcs: more than the cost of any simple
        // path. Potentials stay within a few multiples of it, so require
        // headroom for reduced-cost arithmetic.
        let max_cost = problem.cost.iter().copied().max().unwrap_or(0);
        let art_cost = max_cost
            .checked_add(1)
            .and_then(|c| c.checked_mul(n as i64 + 1))
            .filter(|&c| c <= i64::MAX / 32)
            .ok_or(SimplexError::TooLarge)?;
        if problem.cost.iter().any(|&c| c < 0) {
            return Err(SimplexError::NegativeCost);
        }

        let root = n;
        let all_arcs = m + n;
        // Internal arc i is the problem's arc order[i].
        let order = scatter_order(m);
        let mut source = Vec::with_capacity(all_arcs);
        source.extend(order.iter().map(|&e| problem.source[e as usize]));
        let mut target = Vec::with_capacity(all_arcs);
        target.extend(order.iter().map(|&e| problem.target[e as usize]));
        let mut cost = Vec::with_capacity(all_arcs);
        cost.extend(order.iter().map(|&e| problem.cost[e as usize]));
        let mut flow = vec![0i64; m];
        flow.reserve(n);

        let mut pi = vec![0i64; n + 1];
        let mut parent = vec![NONE; n + 1];
        let mut pred = vec![NONE; n + 1];
        let mut pred_dir = vec![DIR_UP; n + 1];
        let mut thread = vec![0usize; n + 1];
        let mut rev_thread = vec![0usize; n + 1];
        let mut succ_num = vec![1usize; n + 1];
        let mut last_succ = vec![0usize; n + 1];

        // The root's subtree is everything; the thread visits 0, 1, ..., n-1
        // and returns to the root.
        thread[root] = 0;
        rev_thread[0] = root;
        succ_num[root] = n + 1;
        last_succ[root] = if n == 0 { root } else { n - 1 };
        for u in 0..n {
            let e = m + u;
            parent[u] = root;
            pred[u] = e;
            thread[u] = u + 1;
            rev_thread[u + 1] = u;
            last_succ[u] = u;
            let b = problem.supply[u];
            if b >= 0 {
                pred_dir[u] = DIR_UP;
                source.push(u as u32);
                target.push(root as u32);
                flow.push(b);
                cost.push(0);
            } else {
                pred_dir[u] = DIR_DOWN;
                pi[u] = art_cost;
                source.push(root as u32);
                target.push(u as u32);
                flow.push(-b);
                cost.push(art_cost);
            }
        }
        if n == 0 {
            thread[root] = root;
            rev_thread[root] = root;
        }

        let block_size = ((m as f64).sqrt().ceil() as usize).max(10);
        Ok(Solver {
            n,
            m,
            order,
            source,
            target,
            cost,
            flow,
            pi,
            parent,
            pred,
            pred_dir,
            thread,
            rev_thread,
            succ_num,
            last_succ,
            dirty_revs: Vec::new(),
            in_arc: NONE,
            join: NONE,
            u_in: NONE,
            v_in: NONE,
            u_out: NONE,
            delta: 0,
            next_arc: 0,
            block_size,
            pivots: 0,
        })
    }

    fn run(&mut self) -> Result<(), SimplexError> {
        while self.find_entering_arc() {
            self.find_join_node();
            self.find_leaving_arc()?;
            self.change_flow();
            self.update_tree_structure();
            self.update_potential();
            self.pivots += 1;
        }
        // Artificial arcs still carrying flow mean the demand could not be met.
        if self.flow[self.m..].iter().any(|&f| f != 0) {
            return Err(SimplexError::Infeasible);
        }
        Ok(())
    }

    fn into_solution(mut self, problem: &FlowProblem) -> FlowSolution {
        let mut flow = vec![0i64; self.m];
        for (&e, &f) in self.order.iter().zip(&self.flow) {
            flow[e as usize] = f;
        }
        self.pi.truncate(self.n);
        let total_cost = flow
            .iter()
            .zip(&problem.cost)
            .map(|(&f, &c)| i128::from(f) * i128::from(c))
            .sum();
        FlowSolution {
            flow,
            potential: self.pi,
            total_cost,
            pivots: self.pivots,
        }
    }

    /// Block search: scan the real arcs cyclically in blocks of
    /// `block_size` and take the most negative reduced cost of the first
    /// block that has one. Tree arcs have reduced cost exactly zero and all
    /// non-tree arcs sit at flow zero, so no arc state is needed.
    fn find_entering_arc(&mut self) -> bool {
        let m = self.m;
        let source = &self.source[..m];
        let target = &self.target[..m];
        let cost = &self.cost[..m];
        let pi = &self.pi;
        let block = self.block_size;
        let mut min = 0i64;
        let mut best = NONE;
        let mut count = block;
        let start = self.next_arc;
        for range in [start..m, 0..start] {
            let offset = range.start;
            let it = source[range.clone()]
                .iter()
                .zip(&target[range.clone()])
                .zip(&cost[range]);
            for (i, ((&s, &t), &c)) in it.enumerate() {
                let rc = c + pi[s as usize] - pi[t as usize];
                if rc < min {
                    min = rc;
                    best = offset + i;
                }
                count -= 1;
                if count == 0 {
                    if min < 0 {
                        self.in_arc = best;
                        self.next_arc = offset + i + 1;
                        if self.next_arc == m {
                            self.next_arc = 0;
                        }
                        return true;
                    }
                    count = block;
                }
            }
        }
        if min < 0 {
            self.in_arc = best;
            return true;
        }
        false
    }

    /// The join node is the lowest common ancestor of the entering arc's ends.
    fn find_join_node(&mut self) {
        let mut u = self.source[self.in_arc] as usize;
        let mut v = self.target[self.in_arc] as usize;
        while u != v {
            if self.succ_num[u] < self.succ_num[v] {
                u = self.parent[u];
            } else {
                v = self.parent[v];
            }
        }
        self.join = u;
    }

    /// Finds the blocking arc of the cycle closed by the entering arc. Flow
    /// goes along the entering arc (source -> target), so on the source side
    /// the arcs pointing up lose flow, and on the target side the arcs
    /// pointing down. Ties: strict on the first side, non-strict on the
    /// second, which keeps the tree strongly feasible.
    fn find_leaving_arc(&mut self) -> Result<(), SimplexError> {
        let first = self.source[self.in_arc] as usize;
        let second = self.target[self.in_arc] as usize;
        let mut delta = i64::MAX;
        let mut result = 0u8;
        let mut u = first;
        while u != self.join {
            if self.pred_dir[u] == DIR_UP {
                let d = self.flow[self.pred[u]];
                if d < delta {
                    delta = d;
                    self.u_out = u;
                    result = 1;
                }
            }
            u = self.parent[u];
        }
        let mut u = second;
        while u != self.join {
            if self.pred_dir[u] == DIR_DOWN {
                let d = self.flow[self.pred[u]];
                if d <= delta {
                    delta = d;
                    self.u_out = u;
                    result = 2;
                }
            }
            u = self.parent[u];
        }
        match result {
            1 => {
                self.u_in = first;
                self.v_in = second;
            }
            2 => {
                self.u_in = second;
                self.v_in = first;
            }
            _ => return Err(SimplexError::Unbounded),
        }
        self.delta = delta;
        Ok(())
    }

    /// Pushes `delta` units around the cycle.
    fn change_flow(&mut self) {
        let delta = self.delta;
        if delta == 0 {
            return;
        }
        self.flow[self.in_arc] += delta;
        let mut u = self.source[self.in_arc] as usize;
        while u != self.join {
            self.flow[self.pred[u]] -= self.pred_dir[u] * delta;
            u = self.parent[u];
        }
        let mut u = self.target[self.in_arc] as usize;
        while u != self.join {
            self.flow[self.pred[u]] += self.pred_dir[u] * delta;
            u = self.parent[u];
        }
    }

    /// Replaces the leaving arc `pred[u_out]` by the entering arc: the
    /// subtree hanging from `u_out` is re-rooted at `u_in` and attached
    /// below `v_in`, and the thread / subtree-size / last-successor arrays
    /// are updated in time proportional to the moved stem and subtree.
    fn update_tree_structure(&mut self) {
        let (u_in, v_in, u_out, join) = (self.u_in, self.v_in, self.u_out, self.join);
        let old_rev_thread = self.rev_thread[u_out];
        let old_succ_num = self.succ_num[u_out];
        let old_last_succ = self.last_succ[u_out];
        let v_out = self.parent[u_out];
        let in_dir = if u_in == self.source[self.in_arc] as usize {
            DIR_UP
        } else {
            DIR_DOWN
        };

        if u_in == u_out {
            // The moved subtree keeps its root: just re-hang it below v_in.
            self.parent[u_in] = v_in;
            self.pred[u_in] = self.in_arc;
            self.pred_dir[u_in] = in_dir;
            if self.thread[v_in] != u_out {
                // Cut the subtree's thread segment out and splice it in
                // right after v_in.
                let after = self.thread[old_last_succ];
                self.thread[old_rev_thread] = after;
                self.rev_thread[after] = old_rev_thread;
                let after = self.thread[v_in];
                self.thread[v_in] = u_out;
                self.rev_thread[u_out] = v_in;
                self.thread[old_last_succ] = after;
                self.rev_thread[after] = old_last_succ;
            }
        } else {
            // When old_rev_thread == v_in (which implies join == v_out) the
            // thread after the moved part continues after the old subtree.
            let thread_continue = if old_rev_thread == v_in {
                self.thread[old_last_succ]
            } else {
                self.thread[v_in]
            };

            // Walk the stem from u_in up to u_out, reversing parent links and
            // relinking each stem node's thread segment.
            let mut stem = u_in;
            let mut par_stem = v_in;
            let mut last = self.last_succ[u_in];
            let mut after = self.thread[last];
            self.thread[v_in] = u_in;
            self.dirty_revs.clear();
            self.dirty_revs.push(v_in);
            while stem != u_out {
                let next_stem = self.parent[stem];
                self.thread[last] = next_stem;
                self.dirty_revs.push(last);

                // Remove the subtree of `stem` from the thread list.
                let before = self.rev_thread[stem];
                self.thread[before] = after;
                self.rev_thread[after] = before;

                self.parent[stem] = par_stem;
                par_stem = stem;
                stem = next_stem;

                last = if self.last_succ[stem] == self.last_succ[par_stem] {
                    self.rev_thread[par_stem]
                } else {
                    self.last_succ[stem]
                };
                after = self.thread[last];
            }
            self.parent[u_out] = par_stem;
            self.thread[last] = thread_continue;
            self.rev_thread[thread_continue] = last;
            self.last_succ[u_out] = last;

            if old_rev_thread != v_in {
                self.thread[old_rev_thread] = after;
                self.rev_thread[after] = old_rev_thread;
            }
            for i in 0..self.dirty_revs.len() {
                let u = self.dirty_revs[i];
                let t = self.thread[u];
                self.rev_thread[t] = u;
            }

            // Stem nodes take over the pred arc of their old child and get
            // their new subtree sizes and last successors.
            let mut tmp_sc = 0usize;
            let tmp_ls = self.last_succ[u_out];
            let mut u = u_out;
            while u != u_in {
                let p = self.parent[u];
                self.pred[u] = self.pred[p];
                self.pred_dir[u] = -self.pred_dir[p];
                tmp_sc += self.succ_num[u] - self.succ_num[p];
                self.succ_num[u] = tmp_sc;
                self.last_succ[p] = tmp_ls;
                u = p;
            }
            self.pred[u_in] = self.in_arc;
            self.pred_dir[u_in] = in_dir;
            self.succ_num[u_in] = old_succ_num;
        }

        // last_succ from v_in towards the root.
        let up_limit_out = if self.last_succ[join] == v_in {
            join
        } else {
            NONE
        };
        let last_succ_out = self.last_succ[u_out];
        let mut u = v_in;
        while u != NONE && self.last_succ[u] == v_in {
            self.last_succ[u] = last_succ_out;
            u = self.parent[u];
        }

        // last_succ from v_out towards the root.
        let replacement = if join != old_rev_thread && v_in != old_rev_thread {
            Some(old_rev_thread)
        } else if last_succ_out != old_last_succ {
            Some(last_succ_out)
        } else {
            None
        };
        if let Some(new_last) = replacement {
            let mut u = v_out;
            while u != up_limit_out && u != NONE && self.last_succ[u] == old_last_succ {
                self.last_succ[u] = new_last;
                u = self.parent[u];
            }
        }

        // Subtree sizes between the two attachment points and the join.
        let mut u = v_in;
        while u != join {
            self.succ_num[u] += old_succ_num;
            u = self.parent[u];
        }
        let mut u = v_out;
        while u != join {
            self.succ_num[u] -= old_succ_num;
            u = self.parent[u];
        }
    }

    /// Restores zero reduced cost on the entering arc by shifting the
    /// potentials of the moved subtree by `sigma` or, when that subtree is
    /// the larger part of the tree, the potentials of all other nodes by
    /// `-sigma` (potentials only matter up to a common constant). Walking
    /// the smaller side roughly halves the work of this step, which
    /// dominates on grid problems.
    fn update_potential(&mut self) {
        let u_in = self.u_in;
        let sigma =
            self.pi[self.v_in] - self.pi[u_in] - self.pred_dir[u_in] * self.cost[self.in_arc];
        let end = self.thread[self.last_succ[u_in]];
        if 2 * self.succ_num[u_in] <= self.n + 1 {
            let mut u = u_in;
            while u != end {
                self.pi[u] += sigma;
                u = self.thread[u];
            }
        } else {
            // The thread is a cycle through all nodes; the complement of the
            // subtree runs from `end` round to just before `u_in`.
            let mut u = end;
            while u != u_in {
                self.pi[u] -= sigma;
                u = self.thread[u];
            }
            // Keep potentials near zero so that reduced costs cannot overflow.
            let drift = self.pi[self.n];
            if drift.abs() > i64::MAX / 16 {
                self.pi.iter_mut().for_each(|p| *p -= drift);
            }
        }
    }
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;

    /// Small deterministic generator for tests (SplitMix64).
    pub(crate) struct Rng(pub(crate) u64);

    impl Rng {
        pub(crate) fn next_u64(&mut self) -> u64 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^ (z >> 31)
        }
        pub(crate) fn below(&mut self, n: u64) -> u64 {
            self.next_u64() % n
        }
        pub(crate) fn unit(&mut self) -> f64 {
            (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    /// Checks primal feasibility, dual feasibility and complementary
    /// slackness: together they prove the flow optimal, independently of how
    /// it was found. Also checks strong duality and the reported cost.
    pub(crate) fn assert_certified_optimal(problem: &FlowProblem, sol: &FlowSolution) {
        let n = problem.node_count();
        let mut balance = vec![0i128; n];
        let mut cost = 0i128;
        for e in 0..problem.arc_count() {
            let (s, t) = problem.arc(e);
            let f = sol.flow[e];
            assert!(f >= 0, "negative flow on arc {e}");
            balance[s] += i128::from(f);
            balance[t] -= i128::from(f);
            let rc = problem.cost(e) + sol.potential[s] - sol.potential[t];
            assert!(rc >= 0, "arc {e} has negative reduced cost {rc}");
            if f > 0 {
                assert_eq!(rc, 0, "arc {e} carries flow with reduced cost {rc}");
            }
            cost += i128::from(f) * i128::from(problem.cost(e));
        }
        for (u, &b) in balance.iter().enumerate() {
            assert_eq!(
                b,
                i128::from(problem.supply(u)),
                "flow conservation at node {u}"
            );
        }
        assert_eq!(cost, sol.total_cost);
        let dual: i128 = (0..n)
            .map(|u| -i128::from(sol.potential[u]) * i128::from(problem.supply(u)))
            .sum();
        assert_eq!(dual, cost, "strong duality");
    }

    /// Independent solver: successive shortest paths with Bellman-Ford on the
    /// residual graph (arcs uncapacitated, reverse residuals = flow).
    pub(crate) fn ssp_min_cost(problem: &FlowProblem) -> Option<i128> {
        let n = problem.node_count();
        let m = problem.arc_count();
        let mut flow = vec![0i64; m];
        let mut excess: Vec<i64> = (0..n).map(|u| problem.supply(u)).collect();
        while let Some(s) = (0..n).find(|&u| excess[u] > 0) {
            // Bellman-Ford from s over residual arcs.
            let mut dist = vec![i128::MAX; n];
            let mut via: Vec<Option<(usize, bool)>> = vec![None; n];
            dist[s] = 0;
            for _ in 0..n {
                let mut changed = false;
                for (e, &f) in flow.iter().enumerate() {
                    let (a, b) = problem.arc(e);
                    let c = i128::from(problem.cost(e));
                    if dist[a] != i128::MAX && dist[a] + c < dist[b] {
                        dist[b] = dist[a] + c;
                        via[b] = Some((e, true));
                        changed = true;
                    }
                    if f > 0 && dist[b] != i128::MAX && dist[b] - c < dist[a] {
                        dist[a] = dist[b] - c;
                        via[a] = Some((e, false));
                        changed = true;
                    }
                }
                if !changed {
                    break;
                }
            }
            let t = (0..n)
                .filter(|&u| excess[u] < 0 && dist[u] != i128::MAX)
                .min_by_key(|&u| dist[u])?;
            // Bottleneck along the path.
            let mut amount = excess[s].min(-excess[t]);
            let mut v = t;
            while v != s {
                let (e, forward) = via[v].expect("path");
                let (a, b) = problem.arc(e);
                if forward {
                    v = a;
                } else {
                    amount = amount.min(flow[e]);
                    v = b;
                }
            }
            let mut v = t;
            while v != s {
                let (e, forward) = via[v].expect("path");
                let (a, b) = problem.arc(e);
                if forward {
                    flow[e] += amount;
                    v = a;
                } else {
                    flow[e] -= amount;
                    v = b;
                }
            }
            excess[s] -= amount;
            excess[t] += amount;
        }
        Some(
            (0..m)
                .map(|e| i128::from(flow[e]) * i128::from(problem.cost(e)))
                .sum(),
        )
    }

    fn random_problem(rng: &mut Rng, n: usize, extra_arcs: usize, max_cost: u64) -> FlowProblem {
        // Random balanced supplies with many zeros (transit nodes).
        let mut supply = vec![0i64; n];
        for _ in 0..n {
            let a = rng.below(n as u64) as usize;
            let b = rng.below(n as u64) as usize;
            let k = rng.below(20) as i64;
            supply[a] += k;
            supply[b] -= k;
        }
        let mut p = FlowProblem::new(supply, 2 * n + extra_arcs);
        // A bidirectional ring keeps it feasible.
        for u in 0..n {
            let v = (u + 1) % n;
            p.add_arc(u, v, rng.below(max_cost + 1) as i64);
            p.add_arc(v, u, rng.below(max_cost + 1) as i64);
        }
        for _ in 0..extra_arcs {
            let a = rng.below(n as u64) as usize;
            let b = rng.below(n as u64) as usize;
            p.add_arc(a, b, rng.below(max_cost + 1) as i64);
        }
        p
    }

    #[test]
    fn random_problems_match_successive_shortest_paths() {
        let mut rng = Rng(7);
        for case in 0..300 {
            let n = 2 + (case % 13);
            let extra = rng.below(4 * n as u64) as usize;
            // Small cost ranges (including all-zero) stress degeneracy.
            let max_cost = [0, 1, 3, 100][case % 4];
            let p = random_problem(&mut rng, n, extra, max_cost);
            let sol = p.solve().expect("feasible");
            assert_certified_optimal(&p, &sol);
            assert_eq!(Some(sol.total_cost), ssp_min_cost(&p), "case {case}");
        }
    }

    #[test]
    fn larger_random_problems_are_certified() {
        let mut rng = Rng(11);
        for case in 0..20 {
            let n = 200 + 37 * case;
            let p = random_problem(&mut rng, n, 6 * n, [1, 10, 1000][case % 3]);
            let sol = p.solve().expect("feasible");
            assert_certified_optimal(&p, &sol);
        }
    }

    #[test]
    fn detects_unbalanced_infeasible_and_trivial() {
        let mut p = FlowProblem::new(vec![1, -2], 1);
        p.add_arc(0, 1, 1);
        assert_eq!(p.solve().unwrap_err(), SimplexError::Unbalanced);

        // No arc from the source to the sink.
        let mut p = FlowProblem::new(vec![1, -1], 1);
        p.add_arc(1, 0, 1);
        assert_eq!(p.solve().unwrap_err(), SimplexError::Infeasible);

        let p = FlowProblem::new(vec![], 0);
        assert_eq!(p.solve().unwrap().total_cost, 0);
        let p = FlowProblem::new(vec![0, 0, 0], 0);
        assert_eq!(p.solve().unwrap().total_cost, 0);
    }

    #[test]
    fn path_with_two_routes_picks_cheaper() {
        // 0 -> 1 -> 3 costs 2 + 2, 0 -> 2 -> 3 costs 1 + 1.
        let mut p = FlowProblem::new(vec![5, 0, 0, -5], 4);
        p.add_arc(0, 1, 2);
        p.add_arc(1, 3, 2);
        p.add_arc(0, 2, 1);
        p.add_arc(2, 3, 1);
        let sol = p.solve().unwrap();
        assert_eq!(sol.total_cost, 10);
        assert_eq!(sol.flow, vec![0, 0, 5, 5]);
        assert_certified_optimal(&p, &sol);
    }
}
