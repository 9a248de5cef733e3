//! Text as the service's TOML configuration.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|text: &str| {
    match cylindtrack::service::config::ServiceConfig::from_toml(text) {
        // What validates must be usable as it stands.
        Ok(config) => assert!(config.limits.max_message_bytes > 0 && config.limits.idle_timeout_secs > 0.0),
        Err(e) => cylindtrack_fuzz::check_error(&e.into()),
    }
});
