//! Budget presets: thesis Table 4.1 (CEM iterations / samples per iteration by total
//! trajectories per planning step).

use foresight_proto::PlannerKind;

/// Budgets of thesis Table 4.1.
pub const BUDGETS: [u32; 12] = [50, 70, 100, 150, 200, 250, 300, 400, 500, 1000, 2000, 4000];
/// iCEM row of Table 4.1: (iterations, samples in the first iteration).
pub const ICEM: [(u32, u32); 12] = [
    (2, 25),
    (2, 40),
    (3, 40),
    (3, 60),
    (4, 65),
    (4, 85),
    (4, 100),
    (5, 120),
    (5, 150),
    (6, 270),
    (8, 480),
    (10, 900),
];
/// CEM row of Table 4.1 (also used for CEM_MPC, CEM_PETS and MPPI): (iterations, samples per
/// iteration).
pub const CEM: [(u32, u32); 12] = [
    (2, 25),
    (2, 35),
    (2, 50),
    (2, 75),
    (3, 66),
    (3, 83),
    (3, 100),
    (4, 100),
    (4, 125),
    (4, 250),
    (6, 333),
    (8, 500),
];

/// Samples of iteration `i`: `max(2K, ⌊N·γ^{−i}⌋)` (thesis Alg. 2 line 12).
pub fn population_at(population: usize, decay: f32, elites: usize, i: usize) -> usize {
    let n = (population as f64 * (decay as f64).powi(-(i as i32))).floor() as usize;
    n.max(2 * elites).max(1)
}

/// Total samples of `iterations` iterations starting from `population`.
pub fn total(population: usize, iterations: usize, decay: f32, elites: usize) -> usize {
    (0..iterations)
        .map(|i| population_at(population, decay, elites, i))
        .sum()
}

/// (iterations, first-iteration population) for a budget.
///
/// Budgets of Table 4.1 give the table's numbers. Other budgets take the iterations of the
/// largest table budget not above them (the smallest for budgets below 50) and the smallest
/// population whose total over the iterations (with decay γ and the 2K floor) reaches the
/// budget. Random shooting is one iteration of `budget` samples. iCEM uses its row, every
/// other optimizer the CEM row.
pub fn preset(kind: PlannerKind, budget: u32, decay: f32, elites: u32) -> (u32, u32) {
    let budget = budget.max(1);
    if kind == PlannerKind::RandomShooting {
        return (1, budget);
    }
    let (row, decay) = if kind == PlannerKind::Icem {
        (&ICEM, decay)
    } else {
        (&CEM, 1.0)
    };
    if let Some(j) = BUDGETS.iter().position(|&b| b == budget) {
        return row[j];
    }
    let j = BUDGETS.iter().rposition(|&b| b <= budget).unwrap_or(0);
    let iters = row[j].0;
    let mut n = 1usize;
    // Below the 2K floor the total only grows with iterations: take what the floor gives.
    while total(n, iters as usize, decay, elites as usize) < budget as usize && n < budget as usize
    {
        n += 1;
    }
    (iters, n as u32)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_budgets_and_totals() {
        assert_eq!(preset(PlannerKind::Icem, 100, 1.25, 10), (3, 40));
        assert_eq!(preset(PlannerKind::CemMpc, 1000, 1.25, 10), (4, 250));
        assert_eq!(preset(PlannerKind::Icem, 4000, 1.25, 10), (10, 900));
        assert_eq!(preset(PlannerKind::RandomShooting, 77, 1.25, 10), (1, 77));
        // iCEM table totals are close to their budgets.
        for (b, &(it, n)) in BUDGETS.iter().zip(&ICEM) {
            let t = total(n as usize, it as usize, 1.25, 10) as f64;
            assert!((t / *b as f64 - 1.0).abs() < 0.2, "budget {b}: total {t}");
        }
        let (it, n) = preset(PlannerKind::Icem, 128, 1.25, 10);
        assert_eq!(it, 3);
        assert!(total(n as usize, 3, 1.25, 10) >= 128);
        let (it, n) = preset(PlannerKind::Cem, 600, 1.25, 10);
        assert_eq!((it, n), (4, 150));
    }
}
