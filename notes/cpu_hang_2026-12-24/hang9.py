import sys, time, jax, jax.numpy as jnp, numpy as np, envs
from mujoco import mjx
B=int(sys.argv[1]); what=sys.argv[2]
env=envs.make("cable_routing")
opts=envs.compiler_options(env)
keys=jax.random.split(jax.random.PRNGKey(0),B)
s=jax.block_until_ready(jax.jit(jax.vmap(env.reset), compiler_options=opts)(keys))
d=s.pipeline_state
m=env.mjx_model; n=int(sys.argv[3]) if len(sys.argv)>3 else 20
ia, ifin = env.idx.arm_act, env.idx.finger_act
print(ia, ifin, env.mj_model.nu)
def phys(d, q0, q1, grip):
    def sub(d, i):
        alpha = (i + 1.0) / n
        if what == "scatter":
            ctrl = d.ctrl.at[ia].set(q0 + alpha * (q1 - q0)).at[ifin].set(grip)
        elif what == "noctrl":
            ctrl = d.ctrl
        else:
            ctrl = jnp.concatenate([q0 + alpha * (q1 - q0), jnp.full((2,), grip)])
        return mjx.step(m, d.replace(ctrl=ctrl)), None
    return jax.lax.scan(sub, d, jnp.arange(n, dtype=jnp.float32))[0]
f=jax.jit(jax.vmap(lambda d: phys(d, d.ctrl[:6], d.ctrl[:6]+0.01, 0.01)), compiler_options=opts)
c=f.lower(d).compile()
t=time.time(); out=jax.block_until_ready(c(d)); print(B,what,n,"run1", time.time()-t, "nan", bool(jnp.isnan(out.qpos).any()), flush=True)
