"""Model bundles and latent presets: format, validation, the bundled files."""
