//! A `policy.json` of any bytes: read, restored and run on one input row, or refused,
//! never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use pfmarl::rl::ppo::{Checkpoint, PpoAgent};

fuzz_target!(|data: &[u8]| {
    let Ok(checkpoint) = serde_json::from_slice::<Checkpoint>(data) else {
        return;
    };
    let Ok(mut agent) = PpoAgent::from_checkpoint(&checkpoint) else {
        return;
    };
    let obs = vec![0.5f32; agent.obs_len];
    let mut inputs = Vec::new();
    agent.inputs(&obs, &[0], &mut inputs);
    let _ = agent.logits(&inputs, 1);
    let _ = agent.values(&inputs, 1);
});
