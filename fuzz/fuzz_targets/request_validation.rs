//! Request validation: bytes → prost decode of StartEpisode / Act / PlannerSettings / a
//! grpc-timeout value → the handlers' checks (lmap_server::service::fuzzing).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| lmap_server::service::fuzzing::request_validation(data));
