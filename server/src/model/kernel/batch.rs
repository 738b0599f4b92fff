//! Running all members over their rows in parallel: the reusable buffers
//! ([`BatchWorkspace`]), the split of rows into rayon tasks ([`task_count`]), and the two
//! drivers, [`run_batched`] (parallel) and [`run_members`] (on the calling thread), which
//! push each member's rows through the packed kernel or sgemm in calls of at most
//! [`ROW_CHUNK`] rows.
//!
//! Every row's result depends only on its inputs, never on the thread count or on where
//! the rows were cut, so that predictions and rollouts are reproducible on any pool.

use rayon::prelude::*;

use super::head::Decode;
use super::mlp::Mlp;
use super::packed::PackedNets;

/// Largest number of rows of one member pushed through the network in one call (one
/// sgemm per layer): bigger calls amortise the packing of the weights over more rows, but
/// the two hidden-activation buffers of a call must stay in L2.
pub const ROW_CHUNK: usize = 512;
/// Target number of rows of one parallel task of [`run_batched`] when there are many
/// more rows than threads (extra tasks let idle threads steal work).
pub const TASK_ROWS: usize = 768;
/// Parallel tasks per rayon thread of [`run_batched`] (at least, when rows allow).
pub const TASKS_PER_THREAD: usize = 4;
/// Granularity of [`BatchWorkspace`] capacities, rows.
const CAP_ROUND: usize = 64;

/// Reusable buffers of [`run_batched`]: per member `cap` rows of input, two hidden
/// scratch buffers and the output. Grows on demand, never shrinks.
#[derive(Debug, Clone, Default)]
pub struct BatchWorkspace {
    cap: usize,
    input: Vec<f32>,
    buf_a: Vec<f32>,
    buf_b: Vec<f32>,
    out: Vec<f32>,
}

impl BatchWorkspace {
    /// Rows per member the buffers hold.
    pub fn capacity(&self) -> usize {
        self.cap
    }

    /// Makes room for `rows` rows per member of `members` (allocates only when growing).
    pub fn reserve(&mut self, members: &[Mlp], rows: usize) {
        let cap = rows.div_ceil(CAP_ROUND).max(1) * CAP_ROUND;
        let e = members.len();
        let (din, dout, dh) = (
            members[0].in_dim(),
            members[0].out_dim(),
            members[0].max_hidden().max(1),
        );
        // Also correct when the workspace moves to an ensemble of another shape.
        self.cap = cap.max(self.cap);
        let cap = self.cap;
        for (v, width) in [
            (&mut self.input, din),
            (&mut self.buf_a, dh),
            (&mut self.buf_b, dh),
            (&mut self.out, dout),
        ] {
            if v.len() < e * cap * width {
                v.resize(e * cap * width, 0.0);
            }
        }
    }

    /// Output of member `k` after [`run_batched`]: `cap × out` rows (only the first
    /// `counts[k]` are meaningful).
    pub fn output(&self, members: &[Mlp], k: usize) -> &[f32] {
        let dout = members[0].out_dim();
        &self.out[k * self.cap * dout..(k + 1) * self.cap * dout]
    }
}

/// Raw base pointer of a [`BatchWorkspace`] buffer, shared by the tasks of
/// [`run_batched`], which touch disjoint row ranges of it.
#[derive(Clone, Copy)]
struct SharedBuf(*mut f32);
// SAFETY: only used by `run_batched`, whose tasks access pairwise disjoint ranges.
unsafe impl Send for SharedBuf {}
// SAFETY: as above.
unsafe impl Sync for SharedBuf {}

impl SharedBuf {
    /// Rows `r0..r0 + rows` of member `k`'s region (`cap` rows of `width`).
    ///
    /// # Safety
    /// The range must lie inside the buffer and no other live slice may overlap it.
    #[allow(clippy::mut_from_ref)]
    unsafe fn rows(
        &self,
        k: usize,
        cap: usize,
        width: usize,
        r0: usize,
        rows: usize,
    ) -> &mut [f32] {
        std::slice::from_raw_parts_mut(self.0.add((k * cap + r0) * width), rows * width)
    }
}

/// Alignment of the task boundaries inside a member's rows in [`run_batched`]: one row
/// vector of the packed kernel.
const SPLIT_ALIGN: usize = 16;

/// Smallest number of rows of one parallel task (below it, fork/join costs more than
/// balancing gains).
const MIN_TASK_ROWS: usize = 48;

/// Number of parallel tasks of [`run_batched`] for `total` rows on `threads` threads: a
/// multiple of the thread count (so that equal tasks keep every thread equally busy),
/// [`TASKS_PER_THREAD`] per thread, or more when a thread has more than that many
/// [`TASK_ROWS`], or fewer when tasks would have fewer than `MIN_TASK_ROWS` (48) rows.
/// Several tasks per thread let the others steal when a thread is preempted (the trainer
/// or other processes share the cores); with the packed kernel smaller calls cost little.
pub fn task_count(total: usize, threads: usize) -> usize {
    let threads = threads.max(1);
    let per_thread = total
        .div_ceil(threads * TASK_ROWS)
        .max(TASKS_PER_THREAD)
        .min(total / (threads * MIN_TASK_ROWS))
        .max(1);
    (threads * per_thread).min(total.max(1))
}

/// Member `k`'s forward pass over `rows` rows: the packed kernel when the weights are
/// packed, else sgemm through the scratch buffers `a`, `b`.
#[allow(clippy::too_many_arguments)]
#[inline]
fn forward_rows(
    members: &[Mlp],
    packed: Option<&PackedNets>,
    k: usize,
    rows: usize,
    inp: &[f32],
    a: &mut [f32],
    b: &mut [f32],
    o: &mut [f32],
    dec: Option<&Decode<'_>>,
) {
    match packed {
        Some(pk) => pk.forward(&members[k], k, rows, inp, o, dec),
        None => {
            members[k].forward(rows, inp, a, b, o);
            if let Some(d) = dec {
                d.decode_rows(&mut o[..rows * members[k].out_dim()]);
            }
        }
    }
}

/// Checks a batched call's row counts against the workspace and returns
/// `(members, row capacity, input width, output width, widest hidden layer)`.
fn batch_shape(
    members: &[Mlp],
    counts: &[usize],
    ws: &BatchWorkspace,
) -> (usize, usize, usize, usize, usize) {
    let e = members.len();
    assert_eq!(counts.len(), e);
    let cap = ws.cap;
    assert!(
        counts.iter().all(|&c| c <= cap),
        "BatchWorkspace::reserve first"
    );
    let m = &members[0];
    (e, cap, m.in_dim(), m.out_dim(), m.max_hidden().max(1))
}

/// Evaluates `counts[k]` rows on member `k`, for all members at once, in parallel.
///
/// The rows of all members, concatenated, are cut into [`task_count`] equal contiguous
/// ranges, one rayon task each (a multiple of the thread count, so every thread gets the
/// same number of rows, whatever the member count), each boundary moved to a multiple of
/// 16 rows of the member it falls in (full row vectors for the packed kernel); inside a
/// task every member's segment goes through the network in calls of at most
/// [`ROW_CHUNK`] rows. For each call, `gather(k, row0, input)` fills the call's
/// input rows (`input.len() / in_dim` rows starting at member row `row0`), the rows are
/// pushed through member `k` (the packed kernel with `packed`, which must be
/// `members` packed, e.g. [`Members::packed`](super::Members::packed); sgemm without), and `post(k, row0, out)`
/// may transform the output rows in place. Afterwards [`BatchWorkspace::output`] holds the
/// outputs. With `dec`, every output row is decoded ([`Decode::decode_rows`]: data-unit
/// mean delta and variance) before `post` sees it; on the packed kernel this is fused into
/// the last layer. The result of a row depends only on its inputs (not on the thread count
/// or the split). Call [`BatchWorkspace::reserve`] first; does not allocate.
pub fn run_batched<G, P>(
    members: &[Mlp],
    packed: Option<&PackedNets>,
    counts: &[usize],
    ws: &mut BatchWorkspace,
    dec: Option<&Decode<'_>>,
    gather: G,
    post: P,
) where
    G: Fn(usize, usize, &mut [f32]) + Sync,
    P: Fn(usize, usize, &mut [f32]) + Sync,
{
    let (e, cap, din, dout, dh) = batch_shape(members, counts, ws);
    let total: usize = counts.iter().sum();
    if total == 0 {
        return;
    }
    for (v, width) in [
        (&ws.input, din),
        (&ws.buf_a, dh),
        (&ws.buf_b, dh),
        (&ws.out, dout),
    ] {
        assert!(v.len() >= e * cap * width, "BatchWorkspace::reserve first");
    }
    let tasks = task_count(total, rayon::current_num_threads());
    let packed = packed.filter(|p| p.is_ready());
    let (input, buf_a, buf_b, out) = (
        SharedBuf(ws.input.as_mut_ptr()),
        SharedBuf(ws.buf_a.as_mut_ptr()),
        SharedBuf(ws.buf_b.as_mut_ptr()),
        SharedBuf(ws.out.as_mut_ptr()),
    );
    // A task's share of member `k` starts and ends at a multiple of [`SPLIT_ALIGN`] rows
    // of the member (or at its end), so that the packed kernel's row vectors are full
    // except at the end of each member.
    let cut = |t: usize, start: usize, count: usize| -> usize {
        let x = (total * t / tasks).saturating_sub(start);
        if x >= count {
            count
        } else {
            (x.div_ceil(SPLIT_ALIGN) * SPLIT_ALIGN).min(count)
        }
    };
    let run = |t: usize| {
        let mut start = 0;
        for (k, &count) in counts.iter().enumerate() {
            let (seg0, seg1) = (cut(t, start, count), cut(t + 1, start, count));
            start += count;
            let mut r0 = seg0;
            while r0 < seg1 {
                let rows = (seg1 - r0).min(ROW_CHUNK);
                // SAFETY: tasks cover disjoint global row ranges, hence disjoint member row
                // ranges `r0..r0 + rows` (< counts[k] ≤ cap) of every buffer, whose sizes
                // were checked above.
                let (inp, a, b, o) = unsafe {
                    (
                        input.rows(k, cap, din, r0, rows),
                        buf_a.rows(k, cap, dh, r0, rows),
                        buf_b.rows(k, cap, dh, r0, rows),
                        out.rows(k, cap, dout, r0, rows),
                    )
                };
                gather(k, r0, inp);
                forward_rows(members, packed, k, rows, inp, a, b, o, dec);
                post(k, r0, o);
                r0 += rows;
            }
        }
    };
    if tasks == 1 {
        run(0);
    } else {
        (0..tasks).into_par_iter().with_max_len(1).for_each(run);
    }
}

/// [`run_batched`] on the calling thread, for callers that parallelise at a coarser
/// grain (e.g. a rollout task that owns a set of sequences for the whole horizon):
/// member `k`'s `counts[k]` rows go through the network in calls of at most
/// [`ROW_CHUNK`] rows, each call's input filled by `gather(k, row0, input)` and its
/// output (decoded first with `dec`) handed to `post(k, row0, out)`. Same per-row results
/// as [`run_batched`]. Call [`BatchWorkspace::reserve`] first; does not allocate.
pub fn run_members<G, P>(
    members: &[Mlp],
    packed: Option<&PackedNets>,
    counts: &[usize],
    ws: &mut BatchWorkspace,
    dec: Option<&Decode<'_>>,
    mut gather: G,
    mut post: P,
) where
    G: FnMut(usize, usize, &mut [f32]),
    P: FnMut(usize, usize, &mut [f32]),
{
    let (_, cap, din, dout, dh) = batch_shape(members, counts, ws);
    let packed = packed.filter(|p| p.is_ready());
    let BatchWorkspace {
        input,
        buf_a,
        buf_b,
        out,
        ..
    } = ws;
    for (k, &count) in counts.iter().enumerate() {
        let mut r0 = 0;
        while r0 < count {
            let rows = (count - r0).min(ROW_CHUNK);
            let base = k * cap + r0;
            let inp = &mut input[base * din..(base + rows) * din];
            let a = &mut buf_a[base * dh..(base + rows) * dh];
            let b = &mut buf_b[base * dh..(base + rows) * dh];
            let o = &mut out[base * dout..(base + rows) * dout];
            gather(k, r0, inp);
            forward_rows(members, packed, k, rows, inp, a, b, o, dec);
            post(k, r0, o);
            r0 += rows;
        }
    }
}
