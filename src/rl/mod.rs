//! Reinforcement learning on the estimate: an MLP with batched backprop ([`mlp`]),
//! Adam ([`adam`]), independent PPO with a shared policy ([`ppo`]), and training
//! and evaluation over env banks with their filter bank ([`train`]) that survives a
//! kill ([`resume`]), and experiments
//! as plans of independent cells ([`plan`], [`cell`], [`experiment`], [`aggregate`]).

pub mod adam;
pub mod aggregate;
pub mod cell;
pub mod experiment;
pub mod mlp;
pub mod plan;
pub mod ppo;
pub mod resume;
pub mod train;
