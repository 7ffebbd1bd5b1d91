//! The DICT, IMAGE and IMAGE_DICT observations against the package's own,
//! recorded by `scripts/record_rware.py --obs-variants` after random play.

use pfmarl::envs::rware::{DictObservation, ObservationType, RwareConfig, RwareEnv, RwareState};
use serde_json::{Value, json};
use std::io::Read;

fn dict_json(o: &DictObservation) -> Value {
    json!({
        "self": {
            "location": o.location,
            "carrying_shelf": u8::from(o.carrying_shelf),
            "direction": o.direction.code(),
            "on_highway": u8::from(o.on_highway),
        },
        "sensors": o.sensors.iter().map(|c| json!({
            "has_agent": u8::from(c.has_agent),
            "direction": c.direction,
            "local_message": c.local_message,
            "has_shelf": u8::from(c.has_shelf),
            "shelf_requested": u8::from(c.shelf_requested),
        })).collect::<Vec<_>>(),
    })
}

#[test]
fn dict_and_image_observations_match_the_package() {
    let mut text = String::new();
    flate2::read::GzDecoder::new(
        std::fs::File::open("tests/data/rware_obs_variants.jsonl.gz").unwrap(),
    )
    .read_to_string(&mut text)
    .unwrap();
    let mut seen = std::collections::BTreeMap::new();
    for line in text.lines() {
        let v: Value = serde_json::from_str(line).unwrap();
        let config: RwareConfig = serde_json::from_value(v["config"].clone()).unwrap();
        let state: RwareState = serde_json::from_value(v["state"].clone()).unwrap();
        let mut env = RwareEnv::from_config(&config, 0).unwrap();
        env.set_state(&state).unwrap();
        for (i, expected) in v["obs"].as_array().unwrap().iter().enumerate() {
            let got = match config.observation_type {
                ObservationType::Dict => dict_json(&env.dict_observation(i)),
                ObservationType::Image | ObservationType::ImageDict => {
                    let mut img = vec![0.0f32; env.image_len()];
                    env.image_observation_into(i, &mut img);
                    let img: Vec<f64> = img.iter().map(|&x| f64::from(x)).collect();
                    if config.observation_type == ObservationType::Image {
                        json!({ "image": img })
                    } else {
                        let f: Vec<f64> = env
                            .image_features(i)
                            .iter()
                            .map(|&x| f64::from(x))
                            .collect();
                        json!({ "image": img, "features": f })
                    }
                }
                ObservationType::Flattened => unreachable!(),
            };
            // The recorder writes whole floats as ints; compare as numbers.
            let norm = |v: &Value| {
                serde_json::to_string(v)
                    .unwrap()
                    .replace(".0,", ",")
                    .replace(".0]", "]")
            };
            assert_eq!(
                norm(&got),
                norm(expected),
                "{:?} agent {i}",
                config.observation_type
            );
        }
        *seen
            .entry(format!("{:?}", config.observation_type))
            .or_insert(0) += 1;
    }
    assert_eq!(seen.len(), 3, "{seen:?}");
    assert!(seen.values().all(|&n| n >= 10), "{seen:?}");
}
