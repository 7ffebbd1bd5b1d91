//! A saved run's `state.json` of any bytes: parsed and its learner restored and run
//! on one input row, or refused with an error naming the file, never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use pfmarl::rl::ppo::PpoAgent;
use pfmarl::rl::resume::parse_state;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let Ok(state) = parse_state(text, std::path::Path::new("state.json")) else {
        return;
    };
    let Ok(mut agent) = PpoAgent::from_state(&state.agent) else {
        return;
    };
    let obs = vec![0.5f32; agent.obs_len];
    let mut inputs = Vec::new();
    agent.inputs(&obs, &[0], &mut inputs);
    let _ = agent.logits(&inputs, 1);
    let _ = agent.values(&inputs, 1);
});
