//! The `random` policy exported as a plugin library.
wm_abi::export_plugins!(wm_policy_random::PLUGINS);
