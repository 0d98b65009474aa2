# The test suite's end-to-end run: 4 demonstrations, one epoch, 2 trials per cell.
task: bottle
model: {feat_dim: 8, d_model: 16, n_layers: 1, n_heads: 2, latent_dim: 4, enc_layers: 1, conv_channels: 8, current_hidden: 8}
train: {epochs: 1, batch_size: 256, anneal_epochs: 1}
demos: {bottle: 4}
eval: {trials: 2, M: [1, 3], kl_values: [0.0, 1.0e-5], plot: true}
