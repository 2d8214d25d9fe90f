//! Minimising an [`Objective`] over the latent and the pose: Levenberg-Marquardt Gauss-Newton
//! (NF-SLAM), DSP-SLAM's damped Gauss-Newton, and Adam on the same objective.
//!
//! The pose is `T_object_world` with left increments in the normalised frame (see
//! [`crate::objective`]). Every buffer lives in a [`SolverState`] sized for the parameter
//! count: the iterations allocate nothing.

use crate::linalg::{cholesky, cholesky_solve_in_place};
use crate::model::ShapeModel;
use crate::objective::{Costs, Linearisation, Objective};
use crate::pose::Similarity;

/// Which minimiser runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Solver {
    /// Levenberg-Marquardt damped Gauss-Newton with Marquardt's scaling (damping
    /// `mu diag(H)`, `mu *= 0.3` after an accepted step, `* 10` after a rejected one). Stops
    /// when the undamped step predicts a relative decrease below `tolerance` (squared Newton
    /// decrement over E), after an accepted step that decreased E by less than `tolerance`
    /// relatively, when the damping exceeds 1e8, or after `max_evaluations` objective
    /// evaluations.
    LevenbergMarquardt {
        /// Objective evaluations at most (the initial one included).
        max_evaluations: usize,
        /// Relative-decrease tolerance.
        tolerance: f64,
        /// Initial damping mu.
        initial_damping: f64,
    },
    /// DSP-SLAM's joint optimisation: `iterations` Gauss-Newton steps with a constant damping
    /// added to the pose block (`pose_damping` on its diagonal, `scale_damping` more on the
    /// scale), each step scaled by `learning_rate`, no acceptance test.
    DampedGaussNewton {
        /// Steps.
        iterations: usize,
        /// Added to the pose diagonal.
        pose_damping: f64,
        /// Added to the scale diagonal.
        scale_damping: f64,
        /// Step scale.
        learning_rate: f64,
    },
    /// Adam on the gradient of the same objective (learning rate halved at 50 % and 75 % of
    /// the steps).
    Adam {
        /// Steps.
        steps: usize,
        /// Initial learning rate (latent units; the pose tangent takes the same).
        learning_rate: f64,
    },
}

impl Solver {
    /// The same solver with `n` iterations (LM: objective evaluations; damped GN:
    /// iterations; Adam: steps).
    pub fn with_iterations(self, n: usize) -> Solver {
        match self {
            Solver::LevenbergMarquardt {
                tolerance,
                initial_damping,
                ..
            } => Solver::LevenbergMarquardt {
                max_evaluations: n,
                tolerance,
                initial_damping,
            },
            Solver::DampedGaussNewton {
                pose_damping,
                scale_damping,
                learning_rate,
                ..
            } => Solver::DampedGaussNewton {
                iterations: n,
                pose_damping,
                scale_damping,
                learning_rate,
            },
            Solver::Adam { learning_rate, .. } => Solver::Adam {
                steps: n,
                learning_rate,
            },
        }
    }
}

/// Why a solve stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stop {
    /// A convergence test.
    Converged,
    /// The evaluation or step cap.
    MaxIterations,
    /// The objective was not finite at the start or became non-finite.
    Diverged,
    /// The damping limit: no step decreases the objective.
    Stalled,
}

/// Result of [`SolverState::solve`] (the latent is in [`SolverState::latent`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Solved {
    /// Final pose (`T_object_world`).
    pub pose: Similarity,
    /// Objective evaluations (LM) or steps (the other two).
    pub iterations: usize,
    /// E at the start.
    pub initial_cost: f64,
    /// E at the end.
    pub final_cost: f64,
    /// Per-term values at the end.
    pub costs: Costs,
    /// Why it stopped.
    pub stop: Stop,
}

/// Preallocated solver buffers.
#[derive(Debug, Clone)]
pub struct SolverState {
    np: usize,
    d: usize,
    /// The current latent.
    pub latent: Vec<f64>,
    /// z at the current latent.
    pub code: Vec<f64>,
    cand: Vec<f64>,
    delta: Vec<f64>,
    a: Vec<f64>,
    m: Vec<f64>,
    v: Vec<f64>,
    /// Linearisation at the current point (its Hessian gives the pose information).
    pub lin: Linearisation,
}

impl SolverState {
    /// Buffers for an objective with `np` parameters of which `d` are the latent.
    pub fn new(np: usize, d: usize) -> SolverState {
        SolverState {
            np,
            d,
            latent: vec![0.0; d],
            code: vec![0.0; d],
            cand: vec![0.0; d],
            delta: vec![0.0; np],
            a: vec![0.0; np * np],
            m: vec![0.0; np],
            v: vec![0.0; np],
            lin: Linearisation::zeros(np),
        }
    }

    /// Minimises `obj` from `(latent0, pose0)` (`T_object_world`).
    pub fn solve(
        &mut self,
        model: &ShapeModel,
        obj: &mut Objective,
        latent0: &[f64],
        pose0: &Similarity,
        solver: &Solver,
    ) -> Solved {
        debug_assert_eq!(obj.n_params(), self.np);
        self.latent.copy_from_slice(latent0);
        match *solver {
            Solver::LevenbergMarquardt {
                max_evaluations,
                tolerance,
                initial_damping,
            } => self.lm(
                model,
                obj,
                pose0,
                max_evaluations,
                tolerance,
                initial_damping,
            ),
            Solver::DampedGaussNewton {
                iterations,
                pose_damping,
                scale_damping,
                learning_rate,
            } => self.damped_gn(
                model,
                obj,
                pose0,
                iterations,
                pose_damping,
                scale_damping,
                learning_rate,
            ),
            Solver::Adam {
                steps,
                learning_rate,
            } => self.adam(model, obj, pose0, steps, learning_rate),
        }
    }

    fn retract(&self, pose: &Similarity) -> Similarity {
        if self.np > self.d {
            pose.retract(&self.delta[self.d..])
        } else {
            *pose
        }
    }

    /// Solves `(H + damping) delta = -g` into `self.delta`; false if not positive definite.
    fn step(&mut self, mu: f64, pose_damping: f64, scale_damping: f64) -> bool {
        let np = self.np;
        let h = &self.lin.hess;
        self.a.copy_from_slice(h);
        for i in 0..np {
            self.a[i * np + i] += mu * (h[i * np + i] + 1e-9);
            if i >= self.d {
                self.a[i * np + i] += pose_damping;
            }
            self.delta[i] = -self.lin.grad[i];
        }
        if np > self.d {
            self.a[(np - 1) * np + np - 1] += scale_damping;
        }
        match cholesky(&mut self.a, np) {
            Some(l) => {
                cholesky_solve_in_place(l, np, &mut self.delta);
                self.delta.iter().all(|v| v.is_finite())
            }
            None => false,
        }
    }

    fn lm(
        &mut self,
        model: &ShapeModel,
        obj: &mut Objective,
        pose0: &Similarity,
        max_evaluations: usize,
        tolerance: f64,
        initial_damping: f64,
    ) -> Solved {
        let np = self.np;
        let d = self.d;
        let mut pose = *pose0;
        let initial_cost = obj.evaluate(model, &self.latent, &pose);
        let mut costs = obj.costs();
        self.code.copy_from_slice(obj.code());
        let mut evals = 1;
        let done = |s: &Self, pose, evals, costs: Costs, stop| Solved {
            pose,
            iterations: evals,
            initial_cost,
            final_cost: s.lin.cost,
            costs,
            stop,
        };
        if !initial_cost.is_finite() {
            self.lin.cost = initial_cost;
            return done(self, pose, evals, costs, Stop::Diverged);
        }
        obj.linearise(model, &mut self.lin, true);
        let mut mu = initial_damping;
        let mut check_decrement = true;
        while evals < max_evaluations {
            if check_decrement {
                // Undamped prediction g^T H^-1 g (a tiny ridge keeps it defined).
                self.a.copy_from_slice(&self.lin.hess);
                for i in 0..np {
                    self.a[i * np + i] += 1e-12 * self.lin.hess[i * np + i] + 1e-15;
                    self.delta[i] = -self.lin.grad[i];
                }
                let dec = match cholesky(&mut self.a, np) {
                    Some(l) => {
                        cholesky_solve_in_place(l, np, &mut self.delta);
                        -(0..np)
                            .map(|i| self.lin.grad[i] * self.delta[i])
                            .sum::<f64>()
                    }
                    None => f64::INFINITY,
                };
                if dec <= tolerance * self.lin.cost {
                    return done(self, pose, evals, costs, Stop::Converged);
                }
                check_decrement = false;
            }
            if !self.step(mu, 0.0, 0.0) {
                mu *= 10.0;
                if mu > 1e8 {
                    return done(self, pose, evals, costs, Stop::Stalled);
                }
                continue;
            }
            for i in 0..d {
                self.cand[i] = self.latent[i] + self.delta[i];
            }
            let cand_pose = self.retract(&pose);
            let c = obj.evaluate(model, &self.cand, &cand_pose);
            evals += 1;
            if c < self.lin.cost {
                let rel = (self.lin.cost - c) / self.lin.cost.max(1e-300);
                self.latent.copy_from_slice(&self.cand);
                self.code.copy_from_slice(obj.code());
                pose = cand_pose;
                costs = obj.costs();
                obj.linearise(model, &mut self.lin, true);
                mu = (mu * 0.3).max(1e-9);
                check_decrement = true;
                if rel < tolerance {
                    return done(self, pose, evals, costs, Stop::Converged);
                }
            } else {
                mu *= 10.0;
                if mu > 1e8 {
                    return done(self, pose, evals, costs, Stop::Stalled);
                }
            }
        }
        done(self, pose, evals, costs, Stop::MaxIterations)
    }

    #[allow(clippy::too_many_arguments)]
    fn damped_gn(
        &mut self,
        model: &ShapeModel,
        obj: &mut Objective,
        pose0: &Similarity,
        iterations: usize,
        pose_damping: f64,
        scale_damping: f64,
        learning_rate: f64,
    ) -> Solved {
        let d = self.d;
        let mut pose = *pose0;
        let initial_cost = obj.evaluate(model, &self.latent, &pose);
        let mut stop = Stop::MaxIterations;
        for _ in 0..iterations {
            if !self.lin_at_last(model, obj) {
                stop = Stop::Diverged;
                break;
            }
            if !self.step(0.0, pose_damping, scale_damping) {
                stop = Stop::Stalled;
                break;
            }
            for v in self.delta.iter_mut() {
                *v *= learning_rate;
            }
            for i in 0..d {
                self.latent[i] += self.delta[i];
            }
            pose = self.retract(&pose);
            obj.evaluate(model, &self.latent, &pose);
        }
        self.code.copy_from_slice(obj.code());
        let costs = obj.costs();
        obj.linearise(model, &mut self.lin, true);
        if !self.lin.cost.is_finite() {
            stop = Stop::Diverged;
        }
        Solved {
            pose,
            iterations,
            initial_cost,
            final_cost: self.lin.cost,
            costs,
            stop,
        }
    }

    /// Linearises at the last evaluation; false if it was not finite.
    fn lin_at_last(&mut self, model: &ShapeModel, obj: &mut Objective) -> bool {
        obj.linearise(model, &mut self.lin, true);
        self.lin.cost.is_finite()
    }

    fn adam(
        &mut self,
        model: &ShapeModel,
        obj: &mut Objective,
        pose0: &Similarity,
        steps: usize,
        learning_rate: f64,
    ) -> Solved {
        let (np, d) = (self.np, self.d);
        let (b1, b2, eps) = (0.9, 0.999, 1e-8);
        self.m.fill(0.0);
        self.v.fill(0.0);
        let mut pose = *pose0;
        let initial_cost = obj.evaluate(model, &self.latent, &pose);
        let mut stop = Stop::MaxIterations;
        for it in 0..steps {
            obj.linearise(model, &mut self.lin, false);
            if !self.lin.cost.is_finite() {
                stop = Stop::Diverged;
                break;
            }
            let frac = it as f64 / steps.max(1) as f64;
            let lr = learning_rate
                * if frac < 0.5 {
                    1.0
                } else if frac < 0.75 {
                    0.5
                } else {
                    0.25
                };
            let t = (it + 1) as i32;
            for i in 0..np {
                let g = 2.0 * self.lin.grad[i];
                self.m[i] = b1 * self.m[i] + (1.0 - b1) * g;
                self.v[i] = b2 * self.v[i] + (1.0 - b2) * g * g;
                let mh = self.m[i] / (1.0 - b1.powi(t));
                let vh = self.v[i] / (1.0 - b2.powi(t));
                self.delta[i] = -lr * mh / (vh.sqrt() + eps);
            }
            for i in 0..d {
                self.latent[i] += self.delta[i];
            }
            pose = self.retract(&pose);
            obj.evaluate(model, &self.latent, &pose);
        }
        self.code.copy_from_slice(obj.code());
        let costs = obj.costs();
        obj.linearise(model, &mut self.lin, true);
        Solved {
            pose,
            iterations: steps,
            initial_cost,
            final_cost: self.lin.cost,
            costs,
            stop,
        }
    }
}
