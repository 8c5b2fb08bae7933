//! The `ppo-latent` and `ppo-pixels` policies exported as a plugin library.
wm_abi::export_plugins!(wm_ppo::PLUGINS);
