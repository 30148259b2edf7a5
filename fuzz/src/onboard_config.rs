//! `onboard_config`: TOML text through `OnboardConfig::parse` and `validate`, the two steps
//! of `OnboardConfig::load` after reading the file.
//!
//! Beyond never panicking: a config that validates writes TOML that parses back to the same
//! config, which validates again, so `asternav configfile`-style rewriting cannot turn a
//! good config into a bad one.

use asternav_core::onboard::config::OnboardConfig;

/// Parses and validates `data` as a config file; panics when a promise breaks.
pub fn run(data: &[u8]) {
    // `load` reads the file with `read_to_string`, which refuses anything but UTF-8.
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let config = match OnboardConfig::parse(text) {
        Ok(config) => config,
        Err(error) => {
            assert!(!error.to_string().is_empty());
            return;
        }
    };
    if let Err(error) = config.validate() {
        assert!(error.to_string().starts_with("config key "), "{error}");
        return;
    }
    let written = toml::to_string(&config)
        .unwrap_or_else(|e| panic!("a valid config cannot be written as TOML: {e}\n{config:?}"));
    let reread = OnboardConfig::parse(&written)
        .unwrap_or_else(|e| panic!("the TOML of a valid config does not parse: {e}\n{written}"));
    assert_eq!(
        reread, config,
        "the config changed through its TOML:\n{written}"
    );
    reread
        .validate()
        .unwrap_or_else(|e| panic!("a valid config fails validation once rewritten: {e}"));
}
