"""mmot_jax: a JAX functional probabilistic multi-modal 3D multi-object tracker."""
