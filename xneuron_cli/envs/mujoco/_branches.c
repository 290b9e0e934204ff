// One lockstep step of many MuJoCo branches, with the GIL released for the whole step.
//
// xneuron_cli/envs/mujoco/batch.py compiles this on first use and calls xn_step through ctypes. MuJoCo's
// mjb_apply (mjbatch.h) loads each branch's mjSTATE_INTEGRATION row into a thread's mjData, runs
// step_one, and saves the row back, on the batch's threads. step_one does what gymnasium's
// MujocoEnv.do_simulation does (ctrl, mj_step x frame_skip, mj_rnePostConstraint), copies out the mjData
// fields the env's _get_obs reads, then refreshes the kinematics and measures the root body the way
// MujocoEnv._measure does. Same calls in the same order on the same state: the same bits.

#include <string.h>

#include <mujoco/mjbatch.h>
#include <mujoco/mujoco.h>

typedef struct {
  const mjtNum* ctrl;     // (nsim x nu): each branch's action
  int frame_skip;         // mj_step calls per env step
  int nfield;             // mjData fields copied out after the step (what _get_obs reads)
  const long* offset;     // each field's byte offset from d->qpos (the same in every mjData of a model)
  const long* size;       // each field's bytes
  char* const* out;       // each field's output, (nsim x size)
  int root;               // the body whose motion the attributes measure
  int njoint;             // actuated joints measured
  const int* qpos_adr;    // their qpos addresses
  mjtNum* velocity;       // (nsim x 6): mj_objectVelocity of root, local frame
  mjtNum* quat;           // (nsim x 4): xquat of root
  mjtNum* height;         // (nsim): xpos[root].z
  mjtNum* qpos;           // (nsim x njoint)
} xnStep;

static void step_one(const mjModel* m, mjData* d, int sim, void* arg) {
  const xnStep* a = (const xnStep*)arg;
  memcpy(d->ctrl, a->ctrl + (size_t)sim * m->nu, sizeof(mjtNum) * m->nu);
  for (int k = 0; k < a->frame_skip; k++) {
    mj_step(m, d);
  }
  mj_rnePostConstraint(m, d);
  const char* base = (const char*)d->qpos;
  for (int f = 0; f < a->nfield; f++) {
    memcpy(a->out[f] + (size_t)sim * a->size[f], base + a->offset[f], a->size[f]);
  }
  // body positions and velocities are stale after mj_step (they describe the state before the last
  // substep): refresh them before measuring, as MujocoEnv._measure does
  mj_kinematics(m, d);
  mj_comPos(m, d);
  mj_comVel(m, d);
  mj_objectVelocity(m, d, mjOBJ_XBODY, a->root, a->velocity + 6 * (size_t)sim, 1);
  memcpy(a->quat + 4 * (size_t)sim, d->xquat + 4 * a->root, 4 * sizeof(mjtNum));
  a->height[sim] = d->xpos[3 * a->root + 2];
  for (int j = 0; j < a->njoint; j++) {
    a->qpos[(size_t)sim * a->njoint + j] = d->qpos[a->qpos_adr[j]];
  }
}

// Step branches ids[0..nid) of batch b; returns the number of branches in which MuJoCo raised an error.
int xn_step(mjBatch* b, const int* ids, int nid, const xnStep* arg) {
  return mjb_apply(b, ids, nid, step_one, (void*)arg, 1);
}
