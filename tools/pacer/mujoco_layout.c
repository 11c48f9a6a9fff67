#include <stdio.h>
#include <stddef.h>
#include <mujoco/mujoco.h>
#define M(f) printf("pub const MODEL_%s: usize = %zu;\n", #f, offsetof(mjModel, f))
#define D(f) printf("pub const DATA_%s: usize = %zu;\n", #f, offsetof(mjData, f))
#define C(f) printf("pub const CONTACT_%s: usize = %zu;\n", #f, offsetof(mjContact, f))
int main(void) {
  printf("pub const VERSION: i32 = %d;\n", mjVERSION_HEADER);
  M(nq); M(nv); M(nu); M(nbody); M(ngeom); M(opt); M(body_mass); M(body_inertia); M(body_parentid);
  M(geom_bodyid); M(geom_type); M(geom_size); M(body_pos); M(body_subtreemass);
  printf("pub const OPTION_timestep: usize = %zu;\n", offsetof(mjOption, timestep));
  D(time); D(ncon); D(warning); D(qpos); D(qvel); D(ctrl); D(xpos); D(xquat); D(xipos); D(actuator_force); D(contact); D(qfrc_actuator);
  C(geom); C(dist); C(frame);
  printf("pub const CONTACT_SIZE: usize = %zu;\n", sizeof(mjContact));
  printf("pub const WARNING_SIZE: usize = %zu;\n", sizeof(mjWarningStat));
  printf("pub const WARNING_number: usize = %zu;\n", offsetof(mjWarningStat, number));
  printf("pub const WARN_BADQACC: usize = %d;\n", mjWARN_BADQACC);
  printf("pub const WARN_COUNT: usize = %d;\n", mjNWARNING);
  printf("pub const OBJ_BODY: i32 = %d;\n", mjOBJ_BODY);
  printf("pub const MODEL_NUMBER_SIZE: usize = %zu;\n", sizeof(mjtNum));
  return 0;
}
