//! Reinforcement learning on the estimate: an MLP with batched backprop ([`mlp`]),
//! Adam ([`adam`]), independent PPO with a shared policy ([`ppo`]), and training
//! and evaluation over env banks with their filter bank ([`train`]).

pub mod adam;
pub mod experiment;
pub mod mlp;
pub mod ppo;
pub mod train;
