import sys, time, jax, jax.numpy as jnp, envs
from mujoco import mjx
B=int(sys.argv[1]); what=sys.argv[2]
env=envs.make("cable_routing", **({"physics": {"max_contact_points": int(sys.argv[3])}} if len(sys.argv)>3 else {}))
keys=jax.random.split(jax.random.PRNGKey(0),B)
s=jax.jit(jax.vmap(env.reset))(keys)
d=s.pipeline_state
if what=="step":
    f=jax.jit(jax.vmap(mjx.step,in_axes=(None,0)))
elif what=="fwd":
    f=jax.jit(jax.vmap(mjx.forward,in_axes=(None,0)))
elif what=="coll":
    from mujoco.mjx._src import collision_driver
    f=jax.jit(jax.vmap(lambda m,d: collision_driver.collision(m, mjx.kinematics(m,d)),in_axes=(None,0)), compiler_options=envs.compiler_options(env))
t=time.time(); print("compile...", flush=True); c=f.lower(env.mjx_model,d).compile(); print("compiled", time.time()-t, flush=True)
t=time.time(); out=jax.block_until_ready(c(env.mjx_model,d)); print("run1", time.time()-t, flush=True)
