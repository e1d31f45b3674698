"""The CartPole sanity check of the paper: :mod:`.env` (batched CartPole and its variants),
:mod:`.vec_normalize` (sb3's VecNormalize for it), :mod:`.protocol` (the training
protocols), :mod:`.grid` (every (lambda, seed) run), :mod:`.sb3_reference` (the
sb3-contrib reference runs), :mod:`.table_two` (Table II). See docs/cartpole.md."""
