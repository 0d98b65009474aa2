# GPU-host preset: the paper's 100 demonstrations (Table 1), its model and training (Table 2), and
# 500 trials per cell.
task: bottle
n_threads: 16
model: {feat_dim: 64, d_model: 128, n_layers: 4, n_heads: 4, latent_dim: 32, enc_layers: 2, conv_channels: 64, current_hidden: 64}
train: {learning_rate: 1.0e-4, batch_size: 32, epochs: 300, anneal_epochs: 100}
demos: {bottle: 100}
eval: {trials: 500}
