//! A small synthetic dataset with learnable structure, in the D4RL layout, for tests and smoke
//! runs before real data exists.
//!
//! A 2-d point mass: observation `[x, y, vx, vy]`, action `[ax, ay]`. The behaviour policy holds
//! one of four directions for a whole macro (3 steps), chosen with a preference for heading back to
//! the origin, plus small action noise; so macros cluster into a few codes and the choice depends on
//! the state. Reward 1 − |p|; leaving the radius-3 disc is a true terminal; episodes time out at
//! `episode_len` steps.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::dataset::RawDataset;

pub const OBS_DIM: usize = 4;
pub const ACT_DIM: usize = 2;
const DIRECTIONS: [[f32; 2]; 4] = [[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]];

pub fn point_mass(steps: usize, episode_len: usize, seed: u64) -> RawDataset {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut d = RawDataset {
        obs_dim: OBS_DIM,
        act_dim: ACT_DIM,
        observations: Vec::with_capacity(steps * OBS_DIM),
        actions: Vec::with_capacity(steps * ACT_DIM),
        rewards: Vec::with_capacity(steps),
        terminals: Vec::with_capacity(steps),
        timeouts: Vec::with_capacity(steps),
    };
    let reset = |rng: &mut ChaCha8Rng| {
        [
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            0.0,
            0.0,
        ]
    };
    let mut state: [f32; 4] = reset(&mut rng);
    let mut t = 0;
    let mut dir = 0;
    while d.rewards.len() < steps {
        if t % 3 == 0 {
            // Prefer the direction that points back to the origin the most.
            let scores: Vec<f32> = DIRECTIONS
                .iter()
                .map(|u| -(u[0] * state[0] + u[1] * state[1]) * 2.0)
                .collect();
            let weights: Vec<f32> = scores.iter().map(|s| s.exp()).collect();
            let total: f32 = weights.iter().sum();
            let mut pick = rng.random_range(0.0..total);
            dir = 0;
            for (i, w) in weights.iter().enumerate() {
                if pick < *w {
                    dir = i;
                    break;
                }
                pick -= w;
            }
        }
        let action = [
            DIRECTIONS[dir][0] * 0.8 + rng.random_range(-0.05..0.05),
            DIRECTIONS[dir][1] * 0.8 + rng.random_range(-0.05..0.05),
        ];
        d.observations.extend_from_slice(&state);
        d.actions.extend_from_slice(&action);
        state[2] = 0.9 * state[2] + 0.1 * action[0];
        state[3] = 0.9 * state[3] + 0.1 * action[1];
        state[0] += state[2] + rng.random_range(-0.01..0.01);
        state[1] += state[3] + rng.random_range(-0.01..0.01);
        let radius = (state[0] * state[0] + state[1] * state[1]).sqrt();
        t += 1;
        let terminal = radius > 3.0;
        let timeout = !terminal && t >= episode_len;
        d.rewards.push(1.0 - radius);
        d.terminals.push(terminal);
        d.timeouts.push(timeout);
        if terminal || timeout {
            state = reset(&mut rng);
            t = 0;
        }
    }
    d
}
