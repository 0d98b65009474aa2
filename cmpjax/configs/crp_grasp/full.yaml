# GPU-host preset: the paper's data (50 demonstrations per object, 50 free-space motions, Table 1),
# its model and training (Table 2), 50 grasps per object (500 per method) and 500 fist closings.
task: grasp
n_threads: 16
model: {feat_dim: 64, d_model: 128, n_layers: 4, n_heads: 4, latent_dim: 32, enc_layers: 2, conv_channels: 64, current_hidden: 64}
train: {learning_rate: 1.0e-4, batch_size: 32, epochs: 300, anneal_epochs: 100}
demos: {per_object: 50, free_space: 50}
eval: {trials: 50, fist_trials: 500}
