/* guidedog_deploy: the MuJoCo C deployment loop of mjx_guidedog.
 *
 * Reads an export directory (python -m mjx_guidedog.export: export.json + weights.bin + motion.txt)
 * and the scene it names, then runs one episode closed loop at the control rate with exactly the
 * environment's pipeline (mjx_guidedog/env/guidedog.py, REFERENCE §2-§5):
 *
 *   0.3 s PD settle on the default pose (GuideDogEnv._settle), start at the origin heading +x;
 *   reference clip (FT format) with interpolation, slerp, cycle offsets, re-anchored to the robot
 *   at reset and at each cycle wrap; 160-D observation (3-step history of joint angles, IMU roll,
 *   pitch, roll rate, pitch rate delayed by the latency, last absolute targets; 4 future reference
 *   frames) -> normaliser -> MLP -> tanh -> target = default + box * a -> 2nd-order Butterworth ->
 *   linear interpolation over the substeps -> clip to the joint limits and +-0.2 rad of the current
 *   angle -> PD -> clip -> mj_step; optional human gait force at the harness handle; imitation
 *   reward terms; the env's termination (no auto-reset: the episode ends).
 *
 * Modes:  --export DIR [--steps N] [--start-phase S] [--gait CSV [--mass KG] [--gain G]
 *         [--mask FX,FY,FZ] [--gait-start S]] [--csv OUT] [--obs-out OUT] [--actions-out OUT]
 *         [--model SCENE] [--json] [--quiet]
 *         --export DIR --policy-test OBS_FILE --actions-out OUT   (observations in, actions out)
 * Exit status: 0 ok, 2 bad input (missing/corrupt file, wrong format or MuJoCo version), 1 other.
 *
 * Everything is double precision; the training env is float32, so values agree to ~1e-6.
 */
#define _POSIX_C_SOURCE 200809L
#include <errno.h>
#include <math.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <time.h>
#include <unistd.h>

#include <mujoco/mujoco.h>

#include "gd_json.h"
#include "gd_sha256.h"

#ifndef M_PI
#define M_PI 3.14159265358979323846
#endif

#define NJ 12          /* joints / actions */
#define NSENS 16       /* 12 joint angles + roll, pitch, roll rate, pitch rate */
#define MAX_LAYERS 16
#define MAX_FUTURE 16
#define MAX_FILES 64
#define FORMAT "mjx_guidedog.export"
#define FORMAT_VERSION 1
#define EXIT_INPUT 2

/* ------------------------------------------------------------------------------ error handling */
typedef struct {
  char *path;
  char *tmp;
} OutFile;

static struct {
  gj_value *json, *motion_json;
  char *json_text, *motion_text;
  float *weights;
  double *norm_mean, *norm_std;
  double *clip_buf;
  double *gait_force;
  double *ring;
  mjModel *m;
  mjData *d;
  FILE *files[4];
  OutFile outs[4];
  int nouts;
  double *obs_rows;
} G;

static void cleanup(int remove_outputs) {
  for (int i = 0; i < 4; i++)
    if (G.files[i]) { fclose(G.files[i]); G.files[i] = NULL; }
  for (int i = 0; i < G.nouts; i++) {
    if (remove_outputs && G.outs[i].tmp) unlink(G.outs[i].tmp);
    free(G.outs[i].path);
    free(G.outs[i].tmp);
  }
  G.nouts = 0;
  gj_free(G.json); gj_free(G.motion_json);
  free(G.json_text); free(G.motion_text); free(G.weights); free(G.norm_mean); free(G.norm_std);
  free(G.clip_buf); free(G.gait_force); free(G.ring); free(G.obs_rows);
  if (G.d) mj_deleteData(G.d);
  if (G.m) mj_deleteModel(G.m);
  memset(&G, 0, sizeof G);
}

static void die(int code, const char *fmt, ...) {
  va_list ap;
  fputs("error: ", stderr);
  va_start(ap, fmt);
  vfprintf(stderr, fmt, ap);
  va_end(ap);
  fputc('\n', stderr);
  cleanup(1);
  exit(code);
}

static void mj_warning_handler(const char *msg) { fprintf(stderr, "MuJoCo warning: %s\n", msg); }
static void mj_error_handler(const char *msg) {
  fprintf(stderr, "error: MuJoCo: %s\n", msg);
  exit(1);
}

static void *xcalloc(size_t n, size_t size) {
  void *p = calloc(n ? n : 1, size ? size : 1);
  if (!p) die(1, "out of memory");
  return p;
}

/* ------------------------------------------------------------------------------------ file i/o */
static char *read_file(const char *path, size_t *len, size_t max_len, const char *what) {
  FILE *f = fopen(path, "rb");
  if (!f) die(EXIT_INPUT, "%s: %s not found or unreadable (%s)", path, what, strerror(errno));
  struct stat st;
  if (fstat(fileno(f), &st) != 0 || !S_ISREG(st.st_mode)) { fclose(f); die(EXIT_INPUT, "%s: %s is not a regular file", path, what); }
  if ((size_t)st.st_size > max_len) { fclose(f); die(EXIT_INPUT, "%s: %s is too large (%lld bytes)", path, what, (long long)st.st_size); }
  char *buf = malloc((size_t)st.st_size + 1);
  if (!buf) { fclose(f); die(1, "out of memory"); }
  size_t n = fread(buf, 1, (size_t)st.st_size, f);
  fclose(f);
  if (n != (size_t)st.st_size) { free(buf); die(EXIT_INPUT, "%s: could not read the %s", path, what); }
  buf[n] = '\0';
  *len = n;
  return buf;
}

static void sha256_hex(const void *data, size_t n, char hex[65]) {
  gd_sha256 s;
  gd_sha256_init(&s);
  gd_sha256_update(&s, data, n);
  gd_sha256_hex(&s, hex);
}

static int file_sha256(const char *path, char hex[65]) {
  FILE *f = fopen(path, "rb");
  if (!f) return 0;
  gd_sha256 s;
  gd_sha256_init(&s);
  unsigned char buf[65536];
  size_t n;
  while ((n = fread(buf, 1, sizeof buf, f)) > 0) gd_sha256_update(&s, buf, n);
  int ok = !ferror(f);
  fclose(f);
  gd_sha256_hex(&s, hex);
  return ok;
}

static void join_path(char *out, size_t n, const char *dir, const char *name) {
  if (name[0] == '/') snprintf(out, n, "%s", name);
  else if (snprintf(out, n, "%s/%s", dir, name) >= (int)n) die(EXIT_INPUT, "path too long: %s/%s", dir, name);
}

/* An output written under a temporary name and renamed when the run completes. */
static FILE *open_output(const char *path) {
  if (G.nouts >= 4) die(1, "too many outputs");
  OutFile *o = &G.outs[G.nouts];
  size_t n = strlen(path) + 32;
  o->path = xcalloc(n, 1);
  o->tmp = xcalloc(n, 1);
  snprintf(o->path, n, "%s", path);
  snprintf(o->tmp, n, "%s.tmp%ld", path, (long)getpid());
  FILE *f = fopen(o->tmp, "w");
  if (!f) die(EXIT_INPUT, "%s: cannot write (%s)", path, strerror(errno));
  G.files[G.nouts] = f;
  G.nouts++;
  return f;
}

static void commit_outputs(void) {
  for (int i = 0; i < G.nouts; i++) {
    if (G.files[i]) {
      if (fclose(G.files[i]) != 0) die(EXIT_INPUT, "%s: write failed", G.outs[i].path);
      G.files[i] = NULL;
    }
    if (rename(G.outs[i].tmp, G.outs[i].path) != 0) die(EXIT_INPUT, "%s: cannot rename into place (%s)", G.outs[i].path, strerror(errno));
    free(G.outs[i].tmp);
    G.outs[i].tmp = NULL;
  }
}

/* --------------------------------------------------------------------------- JSON field access */
static const char *g_json_path = "export.json";

static const gj_value *field(const gj_value *root, const char *path, gj_type type) {
  char buf[256];
  snprintf(buf, sizeof buf, "%s", path);
  const gj_value *v = root;
  for (char *tok = strtok(buf, "."); tok; tok = strtok(NULL, ".")) {
    if (!v || v->type != GJ_OBJECT) die(EXIT_INPUT, "%s: field '%s': a parent is not an object", g_json_path, path);
    v = gj_get(v, tok);
    if (!v) die(EXIT_INPUT, "%s: field '%s' is missing", g_json_path, path);
  }
  if (v->type != type) die(EXIT_INPUT, "%s: field '%s' must be %s, not %s", g_json_path, path, gj_type_name(type), gj_type_name(v->type));
  return v;
}

static double num_field(const gj_value *root, const char *path) {
  double x = field(root, path, GJ_NUMBER)->number;
  if (!isfinite(x)) die(EXIT_INPUT, "%s: field '%s' is not a finite number", g_json_path, path);
  return x;
}

static double pos_field(const gj_value *root, const char *path) {
  double x = num_field(root, path);
  if (!(x > 0)) die(EXIT_INPUT, "%s: field '%s' must be > 0, got %g", g_json_path, path, x);
  return x;
}

static double nonneg_field(const gj_value *root, const char *path) {
  double x = num_field(root, path);
  if (x < 0) die(EXIT_INPUT, "%s: field '%s' must be >= 0, got %g", g_json_path, path, x);
  return x;
}

static long int_field(const gj_value *root, const char *path, long lo, long hi) {
  const gj_value *v = field(root, path, GJ_NUMBER);
  if (!v->is_integer || v->number < lo || v->number > hi)
    die(EXIT_INPUT, "%s: field '%s' must be an integer in [%ld, %ld], got %g", g_json_path, path, lo, hi, v->number);
  return (long)v->number;
}

static const char *str_field(const gj_value *root, const char *path) {
  return field(root, path, GJ_STRING)->string;
}

static void nums_field(const gj_value *root, const char *path, double *out, int n) {
  const gj_value *v = field(root, path, GJ_ARRAY);
  if (v->n != n) die(EXIT_INPUT, "%s: field '%s' has %d values, expected %d", g_json_path, path, v->n, n);
  for (int i = 0; i < n; i++) {
    if (v->items[i]->type != GJ_NUMBER || !isfinite(v->items[i]->number))
      die(EXIT_INPUT, "%s: field '%s' item %d is not a finite number", g_json_path, path, i);
    out[i] = v->items[i]->number;
  }
}

static void strs_field(const gj_value *root, const char *path, char out[][64], int n) {
  const gj_value *v = field(root, path, GJ_ARRAY);
  if (v->n != n) die(EXIT_INPUT, "%s: field '%s' has %d names, expected %d", g_json_path, path, v->n, n);
  for (int i = 0; i < n; i++) {
    if (v->items[i]->type != GJ_STRING || strlen(v->items[i]->string) >= 64)
      die(EXIT_INPUT, "%s: field '%s' item %d is not a name", g_json_path, path, i);
    snprintf(out[i], 64, "%s", v->items[i]->string);
  }
}

/* ---------------------------------------------------------------------------- quaternion math */
/* (w, x, y, z), MuJoCo's order; the formulas of mjx_guidedog/quat.py in double precision. */
static void q_mul(const double a[4], const double b[4], double o[4]) {
  double r[4] = {a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
                 a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
                 a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
                 a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0]};
  memcpy(o, r, sizeof r);
}
static void q_conj(const double q[4], double o[4]) { o[0] = q[0]; o[1] = -q[1]; o[2] = -q[2]; o[3] = -q[3]; }
static void cross(const double a[3], const double b[3], double o[3]) {
  double r[3] = {a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]};
  memcpy(o, r, sizeof r);
}
static void q_rotate(const double q[4], const double v[3], double o[3]) {
  double t[3], c[3];
  cross(q + 1, v, t);
  for (int i = 0; i < 3; i++) t[i] *= 2.0;
  cross(q + 1, t, c);
  for (int i = 0; i < 3; i++) o[i] = v[i] + q[0] * t[i] + c[i];
}
static double q_yaw(const double q[4]) {
  return atan2(2.0 * (q[0] * q[3] + q[1] * q[2]), 1.0 - 2.0 * (q[2] * q[2] + q[3] * q[3]));
}
static void q_from_yaw(double a, double o[4]) { o[0] = cos(0.5 * a); o[1] = 0; o[2] = 0; o[3] = sin(0.5 * a); }
static void q_standardize(double q[4]) {
  if (q[0] < 0) for (int i = 0; i < 4; i++) q[i] = -q[i];
}
static double norm3(const double v[3]) {
  double s = v[0] * v[0] + v[1] * v[1] + v[2] * v[2];
  return s > 1e-24 ? sqrt(s) : 0.0; /* quat.safe_norm */
}
static void q_normalize(double q[4]) {
  double s = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3];
  if (s > 1e-24) { double n = sqrt(s); for (int i = 0; i < 4; i++) q[i] /= n; }
  else { q[0] = 1; q[1] = q[2] = q[3] = 0; }
}
static void q_to_rotvec(const double qin[4], double r[3]) {
  double q[4] = {qin[0], qin[1], qin[2], qin[3]};
  q_standardize(q);
  double s = norm3(q + 1);
  double angle = 2.0 * atan2(s, q[0]);
  double k = angle < 1e-4 ? 2.0 / q[0] : angle / s;
  for (int i = 0; i < 3; i++) r[i] = k * q[1 + i];
}
static void q_from_rotvec(const double r[3], double q[4]) {
  double angle = norm3(r);
  double k = angle < 1e-4 ? 0.5 - angle * angle / 48.0 : sin(0.5 * angle) / angle;
  q[0] = cos(0.5 * angle);
  for (int i = 0; i < 3; i++) q[1 + i] = k * r[i];
}
static void q_slerp(const double a[4], const double b[4], double t, double o[4]) {
  double ca[4], rel[4], rv[3], step[4];
  q_conj(a, ca);
  q_mul(ca, b, rel);
  q_standardize(rel);
  q_to_rotvec(rel, rv);
  for (int i = 0; i < 3; i++) rv[i] *= t;
  q_from_rotvec(rv, step);
  q_mul(a, step, o);
  q_normalize(o);
}
static double q_angle_between(const double a[4], const double b[4]) {
  double ca[4], rel[4];
  q_conj(a, ca);
  q_mul(ca, b, rel);
  return 2.0 * atan2(norm3(rel + 1), fabs(rel[0]));
}
static void rot_z(double a, const double v[2], double o[2]) {
  double c = cos(a), s = sin(a), x = v[0], y = v[1];
  o[0] = c * x - s * y;
  o[1] = s * x + c * y;
}
static double wrap_angle(double a) {
  double r = fmod(a + M_PI, 2 * M_PI);
  if (r < 0) r += 2 * M_PI;
  return r - M_PI;
}
static double f32(double x) { return (double)(float)x; } /* the env's clip arrays are float32 */

/* ----------------------------------------------------------------------------- reference clip */
typedef struct {
  int n, wrap, off_pos, off_rot;
  double frame_dt, duration;
  double (*pos)[3], (*quat)[4], (*joints)[NJ], (*lin_vel)[3], (*ang_vel)[3], (*joint_vel)[NJ];
  double delta_pos[3], delta_yaw;
} Clip;

typedef struct {
  double pos[3], quat[4], joints[NJ], lin_vel[3], ang_vel[3], joint_vel[NJ];
} RefFrame;

static void mat_from_quat(const double q[4], double R[9]) {
  double w = q[0], x = q[1], y = q[2], z = q[3];
  double r[9] = {1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)};
  memcpy(R, r, sizeof r);
}

/* rotvec(q1 conj(q0)) / dt: motion/clip.py _np_world_angular_velocity */
static void world_ang_vel(const double q0[4], const double q1[4], double dt, double out[3]) {
  double w0 = q0[0], v0[3] = {-q0[1], -q0[2], -q0[3]};
  double w1 = q1[0], v1[3] = {q1[1], q1[2], q1[3]};
  double w = w1 * w0 - (v1[0] * v0[0] + v1[1] * v0[1] + v1[2] * v0[2]);
  double c[3], v[3];
  cross(v1, v0, c);
  for (int i = 0; i < 3; i++) v[i] = w1 * v0[i] + w0 * v1[i] + c[i];
  if (w < 0) { w = -w; for (int i = 0; i < 3; i++) v[i] = -v[i]; }
  double s = sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
  double angle = 2.0 * atan2(s, w);
  double k = s > 1e-12 ? angle / s : 2.0;
  for (int i = 0; i < 3; i++) out[i] = k * v[i] / dt;
}

/* Reads an FT motion file (motion/clip.py parse_motion + make_clip; arrays rounded to float32). */
static void load_clip(const char *path, const double trunk_com[3], Clip *c) {
  size_t len;
  char err[300];
  G.motion_text = read_file(path, &len, 64u << 20, "motion file");
  G.motion_json = gj_parse(G.motion_text, len, err, sizeof err);
  if (!G.motion_json) die(EXIT_INPUT, "%s: bad motion file: not valid JSON (%s)", path, err);
  const gj_value *r = G.motion_json;
  if (r->type != GJ_OBJECT) die(EXIT_INPUT, "%s: bad motion file: expected a JSON object", path);
  const char *keys[] = {"LoopMode", "FrameDuration", "EnableCycleOffsetPosition", "EnableCycleOffsetRotation", "Frames"};
  for (int i = 0; i < 5; i++)
    if (!gj_get(r, keys[i])) die(EXIT_INPUT, "%s: bad motion file: missing key '%s'", path, keys[i]);
  const gj_value *mode = gj_get(r, "LoopMode");
  if (mode->type != GJ_STRING || (strcmp(mode->string, "Wrap") && strcmp(mode->string, "Clamp")))
    die(EXIT_INPUT, "%s: bad motion file: LoopMode must be 'Wrap' or 'Clamp'", path);
  const gj_value *dt = gj_get(r, "FrameDuration");
  if (dt->type != GJ_NUMBER || !isfinite(dt->number) || dt->number <= 0)
    die(EXIT_INPUT, "%s: bad motion file: FrameDuration must be a positive number", path);
  const gj_value *op = gj_get(r, "EnableCycleOffsetPosition"), *orr = gj_get(r, "EnableCycleOffsetRotation");
  if (op->type != GJ_BOOL || orr->type != GJ_BOOL)
    die(EXIT_INPUT, "%s: bad motion file: EnableCycleOffset* must be true or false", path);
  const gj_value *frames = gj_get(r, "Frames");
  if (frames->type != GJ_ARRAY) die(EXIT_INPUT, "%s: bad motion file: Frames must be a list", path);
  int n = frames->n;
  if (n < 2) die(EXIT_INPUT, "%s: bad motion file: needs at least 2 frames, has %d", path, n);
  c->n = n;
  c->wrap = strcmp(mode->string, "Wrap") == 0;
  c->off_pos = op->boolean;
  c->off_rot = orr->boolean;
  c->frame_dt = dt->number;
  c->duration = (n - 1) * c->frame_dt;
  /* one buffer: 6 per-frame arrays (3 + 4 + 12 + 3 + 3 + 12 = 37 doubles a frame) */
  G.clip_buf = xcalloc((size_t)n * 37, sizeof(double));
  double *b = G.clip_buf;
  c->pos = (double(*)[3])b; b += 3 * (size_t)n;
  c->quat = (double(*)[4])b; b += 4 * (size_t)n;
  c->joints = (double(*)[NJ])b; b += NJ * (size_t)n;
  c->lin_vel = (double(*)[3])b; b += 3 * (size_t)n;
  c->ang_vel = (double(*)[3])b; b += 3 * (size_t)n;
  c->joint_vel = (double(*)[NJ])b;
  for (int i = 0; i < n; i++) {
    const gj_value *row = frames->items[i];
    if (row->type != GJ_ARRAY || row->n != 19)
      die(EXIT_INPUT, "%s: bad motion file: frame %d has %d values, expected 19", path, i, row->type == GJ_ARRAY ? row->n : 0);
    double x[19];
    for (int j = 0; j < 19; j++) {
      if (row->items[j]->type != GJ_NUMBER || !isfinite(row->items[j]->number))
        die(EXIT_INPUT, "%s: bad motion file: frame %d value %d is not a finite number", path, i, j);
      x[j] = row->items[j]->number;
    }
    double q[4] = {x[6], x[3], x[4], x[5]};
    double qn = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    if (qn < 1e-6) die(EXIT_INPUT, "%s: bad motion file: frame %d has a zero quaternion", path, i);
    for (int k = 0; k < 4; k++) q[k] /= qn;
    double R[9];
    mat_from_quat(q, R);
    for (int k = 0; k < 3; k++)
      c->pos[i][k] = x[k] - (R[3 * k] * trunk_com[0] + R[3 * k + 1] * trunk_com[1] + R[3 * k + 2] * trunk_com[2]);
    /* make_clip normalises again (a no-op up to rounding) and makes the quats hemisphere-continuous */
    qn = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    for (int k = 0; k < 4; k++) c->quat[i][k] = q[k] / qn;
    for (int k = 0; k < NJ; k++) c->joints[i][k] = x[7 + k];
  }
  if (c->quat[0][0] < 0) for (int k = 0; k < 4; k++) c->quat[0][k] = -c->quat[0][k];
  for (int i = 1; i < n; i++) {
    double dot = 0;
    for (int k = 0; k < 4; k++) dot += c->quat[i][k] * c->quat[i - 1][k];
    if (dot < 0) for (int k = 0; k < 4; k++) c->quat[i][k] = -c->quat[i][k];
  }
  double x0 = c->pos[0][0], y0 = c->pos[0][1];
  for (int i = 0; i < n; i++) { c->pos[i][0] -= x0; c->pos[i][1] -= y0; }
  for (int k = 0; k < 3; k++) c->delta_pos[k] = c->pos[n - 1][k] - c->pos[0][k];
  c->delta_pos[2] = 0;
  c->delta_yaw = wrap_angle(q_yaw(c->quat[n - 1]) - q_yaw(c->quat[0]));
  /* segment slopes, then per-frame central differences (make_clip) */
  double fdt = c->frame_dt;
  double (*sv)[3] = (double(*)[3])xcalloc((size_t)(n - 1) * 3, sizeof(double));
  double (*sw)[3] = (double(*)[3])xcalloc((size_t)(n - 1) * 3, sizeof(double));
  double (*sq)[NJ] = (double(*)[NJ])xcalloc((size_t)(n - 1) * NJ, sizeof(double));
  for (int i = 0; i < n - 1; i++) {
    for (int k = 0; k < 3; k++) sv[i][k] = (c->pos[i + 1][k] - c->pos[i][k]) / fdt;
    world_ang_vel(c->quat[i], c->quat[i + 1], fdt, sw[i]);
    for (int k = 0; k < NJ; k++) sq[i][k] = (c->joints[i + 1][k] - c->joints[i][k]) / fdt;
  }
  for (int i = 1; i < n - 1; i++) {
    for (int k = 0; k < 3; k++) {
      c->lin_vel[i][k] = 0.5 * (sv[i - 1][k] + sv[i][k]);
      c->ang_vel[i][k] = 0.5 * (sw[i - 1][k] + sw[i][k]);
    }
    for (int k = 0; k < NJ; k++) c->joint_vel[i][k] = 0.5 * (sq[i - 1][k] + sq[i][k]);
  }
  if (c->wrap) {
    double back = c->off_rot ? -c->delta_yaw : 0.0, t[2];
    rot_z(back, sv[n - 2], t);
    c->lin_vel[0][0] = 0.5 * (t[0] + sv[0][0]);
    c->lin_vel[0][1] = 0.5 * (t[1] + sv[0][1]);
    c->lin_vel[0][2] = 0.5 * (sv[n - 2][2] + sv[0][2]);
    rot_z(back, sw[n - 2], t);
    c->ang_vel[0][0] = 0.5 * (t[0] + sw[0][0]);
    c->ang_vel[0][1] = 0.5 * (t[1] + sw[0][1]);
    c->ang_vel[0][2] = 0.5 * (sw[n - 2][2] + sw[0][2]);
    for (int k = 0; k < NJ; k++) c->joint_vel[0][k] = c->joint_vel[n - 1][k] = 0.5 * (sq[n - 2][k] + sq[0][k]);
    rot_z(-back, c->lin_vel[0], c->lin_vel[n - 1]);
    c->lin_vel[n - 1][2] = c->lin_vel[0][2];
    rot_z(-back, c->ang_vel[0], c->ang_vel[n - 1]);
    c->ang_vel[n - 1][2] = c->ang_vel[0][2];
  } else {
    memcpy(c->lin_vel[0], sv[0], sizeof sv[0]);
    memcpy(c->ang_vel[0], sw[0], sizeof sw[0]);
    memcpy(c->joint_vel[0], sq[0], sizeof sq[0]);
    memcpy(c->lin_vel[n - 1], sv[n - 2], sizeof sv[0]);
    memcpy(c->ang_vel[n - 1], sw[n - 2], sizeof sw[0]);
    memcpy(c->joint_vel[n - 1], sq[n - 2], sizeof sq[0]);
  }
  free(sv); free(sw); free(sq);
  for (size_t i = 0; i < (size_t)n * 37; i++) G.clip_buf[i] = f32(G.clip_buf[i]);
  for (int k = 0; k < 3; k++) c->delta_pos[k] = f32(c->delta_pos[k]);
  c->delta_yaw = f32(c->delta_yaw);
  gj_free(G.motion_json); G.motion_json = NULL;
  free(G.motion_text); G.motion_text = NULL;
}

/* motion/clip.py _cycle_offset_xy */
static void cycle_offset_xy(const double d[2], double dyaw, double k, double out[2]) {
  double half = 0.5 * dyaw, s = sin(half);
  double mag = fabs(s) < 1e-6 ? k : sin(k * half) / s;
  double phi = (k - 1.0) * half, r[2];
  rot_z(phi, d, r);
  out[0] = mag * r[0];
  out[1] = mag * r[1];
}

/* motion/clip.py frame_at: the clip at time t (s), relative to frame 0 at x = y = 0. */
static void frame_at(const Clip *c, double t, RefFrame *f) {
  int n = c->n;
  double cycle, tau;
  int moving = 1;
  if (c->wrap) {
    cycle = floor(t / c->duration);
    tau = t - cycle * c->duration;
  } else {
    cycle = 0;
    tau = t < 0 ? 0 : t > c->duration ? c->duration : t;
    moving = t >= 0 && t <= c->duration;
  }
  double fr = tau / c->frame_dt, fround = nearbyint(fr);
  if (fabs(fr - fround) < 1e-4) fr = fround; /* exact frames despite rounding */
  if (fr < 0) fr = 0;
  if (fr > n - 1.0) fr = n - 1.0;
  int i0 = (int)floor(fr);
  if (i0 > n - 2) i0 = n - 2;
  if (i0 < 0) i0 = 0;
  int i1 = i0 + 1;
  double a = fr - i0;
#define LERP(arr, k) (c->arr[i0][k] + a * (c->arr[i1][k] - c->arr[i0][k]))
  for (int k = 0; k < 3; k++) {
    f->pos[k] = LERP(pos, k);
    f->lin_vel[k] = moving ? LERP(lin_vel, k) : 0.0;
    f->ang_vel[k] = moving ? LERP(ang_vel, k) : 0.0;
  }
  for (int k = 0; k < NJ; k++) {
    f->joints[k] = LERP(joints, k);
    f->joint_vel[k] = moving ? LERP(joint_vel, k) : 0.0;
  }
#undef LERP
  q_slerp(c->quat[i0], c->quat[i1], a, f->quat);
  if (c->wrap) {
    if (c->off_rot) {
      double turn[4], t3[3];
      q_from_yaw(cycle * c->delta_yaw, turn);
      q_rotate(turn, f->pos, t3); memcpy(f->pos, t3, sizeof t3);
      q_mul(turn, f->quat, f->quat);
      q_rotate(turn, f->lin_vel, t3); memcpy(f->lin_vel, t3, sizeof t3);
      q_rotate(turn, f->ang_vel, t3); memcpy(f->ang_vel, t3, sizeof t3);
      if (c->off_pos) {
        double off[2];
        cycle_offset_xy(c->delta_pos, c->delta_yaw, cycle, off);
        f->pos[0] += off[0];
        f->pos[1] += off[1];
      }
    } else if (c->off_pos) {
      for (int k = 0; k < 3; k++) f->pos[k] += cycle * c->delta_pos[k];
    }
  }
}

/* ----------------------------------------------------------------------------------- the export */
typedef struct {
  /* policy */
  int obs_dim, nlayers, layer_in[MAX_LAYERS], layer_out[MAX_LAYERS], layer_relu[MAX_LAYERS], max_width;
  const float *kernel[MAX_LAYERS], *bias[MAX_LAYERS];
  double norm_clip;
  double act_scale[NJ], act_offset[NJ], act_clip;
  /* robot */
  char joint_names[NJ][64], hip[4][64], thigh[4][64], calf[4][64], foot[4][64];
  char trunk_body[64], harness_body[64], handle_site[64], trunk_geom[64];
  double default_pose[NJ], kp[NJ], kd[NJ], torque_limit, lower[NJ], upper[NJ], foot_radius;
  /* control */
  double sim_dt, ctrl_dt, fb[3], fa[3], max_target_delta, latency, warmup_s;
  int n_substeps;
  double reset_qpos[64];
  int n_reset_qpos;
  /* observation */
  int history, n_future, future[MAX_FUTURE], frame_dim, base_obs_dim;
  /* reward / episode */
  double w_pose, w_joint_vel, w_ee, w_root_pose, w_root_vel, w_force, w_height;
  double k_pose, k_joint_vel, k_ee, k_root_pose, k_root_vel, force_lambda, height_lambda;
  int max_steps;
  double max_root_pos_error, max_root_rot_error, joint_limit_margin, trunk_clearance, link_clearance, max_joint_vel;
  double hold_heading_max_rad; /* episode.hold_heading_max_rad: heading error kept at the wrap */
  double hold_progress_max_m;  /* episode.hold_progress_max_m: the reference's lead kept along its heading */
  double anchor_phase;         /* episode.anchor_phase: where in the cycle the reference re-anchors */
  int anchors_per_cycle;       /* episode.anchors_per_cycle */
  /* gait */
  double gait_gain, gait_mask[3], gait_mass;
  /* files */
  char scene[4096], model_dir[4096], motion_path[4096], stage[64];
  int nfiles;
  char file_rel[MAX_FILES][512], file_sha[MAX_FILES][65];
  double trunk_com[3];
  int nq, nv, nu, nbody;
} Export;

static void load_export(const char *dir, Export *e, int need_model) {
  static char json_path[4200];
  join_path(json_path, sizeof json_path, dir, "export.json");
  g_json_path = json_path;
  struct stat st;
  if (stat(dir, &st) != 0 || !S_ISDIR(st.st_mode)) die(EXIT_INPUT, "%s: export directory not found", dir);
  size_t len;
  char err[300];
  G.json_text = read_file(json_path, &len, 64u << 20, "export description");
  G.json = gj_parse(G.json_text, len, err, sizeof err);
  if (!G.json) die(EXIT_INPUT, "%s: corrupt export description: not valid JSON (%s)", json_path, err);
  const gj_value *r = G.json;
  if (r->type != GJ_OBJECT) die(EXIT_INPUT, "%s: corrupt export description: not a JSON object", json_path);
  const gj_value *fmt = gj_get(r, "format");
  if (!fmt || fmt->type != GJ_STRING || strcmp(fmt->string, FORMAT))
    die(EXIT_INPUT, "%s: not an mjx_guidedog export (its 'format' is not \"%s\")", json_path, FORMAT);
  const gj_value *ver = gj_get(r, "format_version");
  if (!ver || ver->type != GJ_NUMBER || !ver->is_integer)
    die(EXIT_INPUT, "%s: field 'format_version' is missing or not an integer", json_path);
  if (ver->number != FORMAT_VERSION)
    die(EXIT_INPUT, "%s: export format version %g, this deployment loop reads version %d (re-export the checkpoint "
        "with this mjx_guidedog)", json_path, ver->number, FORMAT_VERSION);
  const char *mjv = str_field(r, "mujoco_version");
  if (strcmp(mjv, mj_versionString()))
    die(EXIT_INPUT, "%s: exported with MuJoCo %s, but this loop runs MuJoCo %s (physics would differ: "
        "re-export with the installed mujoco, or rebuild against %s)", json_path, mjv, mj_versionString(), mjv);
  const gj_value *src = gj_get(r, "source");
  const gj_value *stage = src ? gj_get(src, "stage") : NULL;
  snprintf(e->stage, sizeof e->stage, "%s", stage && stage->type == GJ_STRING ? stage->string : "");

  /* policy network */
  e->obs_dim = (int)int_field(r, "policy.obs_dim", 1, 100000);
  int action_dim = (int)int_field(r, "policy.action_dim", NJ, NJ);
  const gj_value *layers = field(r, "policy.layers", GJ_ARRAY);
  if (layers->n < 1 || layers->n > MAX_LAYERS) die(EXIT_INPUT, "%s: field 'policy.layers' must hold 1-%d layers", json_path, MAX_LAYERS);
  e->nlayers = layers->n;
  long count = int_field(r, "policy.weights_count", 1, 1L << 30);
  long offsets[MAX_LAYERS][2];
  e->max_width = e->obs_dim;
  for (int i = 0; i < e->nlayers; i++) {
    const gj_value *L = layers->items[i];
    if (L->type != GJ_OBJECT) die(EXIT_INPUT, "%s: policy.layers[%d] is not an object", json_path, i);
    e->layer_in[i] = (int)int_field(L, "in", 1, 1 << 16);
    e->layer_out[i] = (int)int_field(L, "out", 1, 1 << 16);
    offsets[i][0] = int_field(L, "kernel_offset", 0, count);
    offsets[i][1] = int_field(L, "bias_offset", 0, count);
    const char *act = str_field(L, "activation");
    int last = i == e->nlayers - 1;
    if (strcmp(act, last ? "none" : "relu"))
      die(EXIT_INPUT, "%s: policy.layers[%d] activation '%s', expected '%s'", json_path, i, act, last ? "none" : "relu");
    e->layer_relu[i] = !last;
    if ((i == 0 && e->layer_in[0] != e->obs_dim) || (i > 0 && e->layer_in[i] != e->layer_out[i - 1]))
      die(EXIT_INPUT, "%s: policy.layers[%d] takes %d inputs, expected %d", json_path, i, e->layer_in[i],
          i ? e->layer_out[i - 1] : e->obs_dim);
    long kn = (long)e->layer_in[i] * e->layer_out[i];
    if (offsets[i][0] + kn > count || offsets[i][1] + e->layer_out[i] > count)
      die(EXIT_INPUT, "%s: policy.layers[%d] lies outside the %ld weights", json_path, i, count);
    if (e->layer_out[i] > e->max_width) e->max_width = e->layer_out[i];
  }
  if (e->layer_out[e->nlayers - 1] != 2 * action_dim)
    die(EXIT_INPUT, "%s: the last layer gives %d outputs, expected %d", json_path, e->layer_out[e->nlayers - 1], 2 * action_dim);
  /* weights file: exact size, digest, finite values */
  const char *wname = str_field(r, "policy.weights_file");
  if (strcmp(str_field(r, "policy.weights_dtype"), "float32-le")) die(EXIT_INPUT, "%s: policy.weights_dtype must be float32-le", json_path);
  char wpath[4200];
  join_path(wpath, sizeof wpath, dir, wname);
  size_t wlen;
  char *wbytes = read_file(wpath, &wlen, (size_t)count * 4 + (1u << 20), "weights file");
  if (wlen != (size_t)count * 4) {
    free(wbytes);
    die(EXIT_INPUT, "%s: weights file has %zu bytes, export.json says %ld float32 = %ld bytes (truncated or foreign file)",
        wpath, wlen, count, count * 4);
  }
  char hex[65];
  sha256_hex(wbytes, wlen, hex);
  if (strcmp(hex, str_field(r, "policy.weights_sha256"))) {
    free(wbytes);
    die(EXIT_INPUT, "%s: weights file is corrupt (sha256 %s differs from export.json's)", wpath, hex);
  }
  G.weights = xcalloc((size_t)count, sizeof(float));
  for (long i = 0; i < count; i++) {
    const unsigned char *b = (const unsigned char *)wbytes + 4 * i;
    uint32_t u = (uint32_t)b[0] | (uint32_t)b[1] << 8 | (uint32_t)b[2] << 16 | (uint32_t)b[3] << 24;
    float x;
    memcpy(&x, &u, 4);
    if (!isfinite(x)) { free(wbytes); die(EXIT_INPUT, "%s: weight %ld is not finite", wpath, i); }
    G.weights[i] = x;
  }
  free(wbytes);
  for (int i = 0; i < e->nlayers; i++) {
    e->kernel[i] = G.weights + offsets[i][0];
    e->bias[i] = G.weights + offsets[i][1];
  }
  /* normaliser */
  G.norm_mean = xcalloc((size_t)e->obs_dim, sizeof(double));
  G.norm_std = xcalloc((size_t)e->obs_dim, sizeof(double));
  nums_field(r, "normalizer.mean", G.norm_mean, e->obs_dim);
  nums_field(r, "normalizer.var", G.norm_std, e->obs_dim);
  double eps = pos_field(r, "normalizer.std_eps");
  for (int i = 0; i < e->obs_dim; i++) {
    if (G.norm_std[i] < 0) die(EXIT_INPUT, "%s: normalizer.var[%d] is negative", json_path, i);
    G.norm_std[i] = fmax(sqrt(G.norm_std[i]), eps);
  }
  e->norm_clip = pos_field(r, "normalizer.clip");
  nums_field(r, "action.scale", e->act_scale, NJ);
  nums_field(r, "action.offset", e->act_offset, NJ);
  e->act_clip = pos_field(r, "action.clip");

  /* observation layout */
  e->history = (int)int_field(r, "observation.history", 1, 16);
  e->frame_dim = (int)int_field(r, "observation.frame_dim", 19, 19);
  (void)int_field(r, "observation.sensor_dim", NSENS, NSENS);
  const gj_value *fut = field(r, "observation.future_steps", GJ_ARRAY);
  if (fut->n < 1 || fut->n > MAX_FUTURE) die(EXIT_INPUT, "%s: observation.future_steps must hold 1-%d steps", json_path, MAX_FUTURE);
  e->n_future = fut->n;
  for (int i = 0; i < fut->n; i++) {
    if (fut->items[i]->type != GJ_NUMBER || !fut->items[i]->is_integer || fut->items[i]->number < 0 || fut->items[i]->number > 100000)
      die(EXIT_INPUT, "%s: observation.future_steps[%d] is not a step count", json_path, i);
    e->future[i] = (int)fut->items[i]->number;
  }
  e->base_obs_dim = e->history * (NJ + 4 + NJ) + e->n_future * e->frame_dim;
  if ((int)int_field(r, "observation.dim", 1, 100000) != e->obs_dim)
    die(EXIT_INPUT, "%s: observation.dim differs from policy.obs_dim", json_path);
  if (e->obs_dim < e->base_obs_dim || e->obs_dim > e->base_obs_dim + 5)
    die(EXIT_INPUT, "%s: policy takes %d inputs; the observation layout gives %d (+ up to 5 extra inputs)", json_path,
        e->obs_dim, e->base_obs_dim);

  /* robot */
  strs_field(r, "robot.joint_names", e->joint_names, NJ);
  strs_field(r, "robot.hip_bodies", e->hip, 4);
  strs_field(r, "robot.thigh_bodies", e->thigh, 4);
  strs_field(r, "robot.calf_bodies", e->calf, 4);
  strs_field(r, "robot.foot_bodies", e->foot, 4);
  snprintf(e->trunk_body, 64, "%s", str_field(r, "robot.trunk_body"));
  snprintf(e->harness_body, 64, "%s", str_field(r, "robot.harness_body"));
  snprintf(e->handle_site, 64, "%s", str_field(r, "robot.handle_site"));
  snprintf(e->trunk_geom, 64, "%s", str_field(r, "robot.trunk_geom"));
  nums_field(r, "robot.default_pose", e->default_pose, NJ);
  nums_field(r, "robot.kp", e->kp, NJ);
  nums_field(r, "robot.kd", e->kd, NJ);
  nums_field(r, "robot.joint_lower", e->lower, NJ);
  nums_field(r, "robot.joint_upper", e->upper, NJ);
  e->torque_limit = pos_field(r, "robot.torque_limit");
  e->foot_radius = nonneg_field(r, "robot.foot_radius");

  /* control */
  e->sim_dt = pos_field(r, "control.sim_dt");
  e->n_substeps = (int)int_field(r, "control.n_substeps", 1, 100000);
  e->ctrl_dt = e->sim_dt * e->n_substeps;
  if (fabs(num_field(r, "control.ctrl_dt") - e->ctrl_dt) > 1e-9)
    die(EXIT_INPUT, "%s: control.ctrl_dt is not sim_dt x n_substeps", json_path);
  nums_field(r, "control.filter.b", e->fb, 3);
  nums_field(r, "control.filter.a", e->fa, 3);
  if (e->fa[0] != 1.0) die(EXIT_INPUT, "%s: control.filter.a[0] must be 1", json_path);
  e->max_target_delta = pos_field(r, "control.max_target_delta");
  e->latency = nonneg_field(r, "control.latency");
  e->warmup_s = nonneg_field(r, "control.warmup_s");
  const gj_value *rq = field(r, "control.reset_qpos", GJ_ARRAY);
  if (rq->n < 7 || rq->n > 64) die(EXIT_INPUT, "%s: control.reset_qpos has %d values", json_path, rq->n);
  e->n_reset_qpos = rq->n;
  nums_field(r, "control.reset_qpos", e->reset_qpos, rq->n);

  /* reward, episode, gait */
  e->w_pose = num_field(r, "reward.w_pose");
  e->w_joint_vel = num_field(r, "reward.w_joint_vel");
  e->w_ee = num_field(r, "reward.w_end_effector");
  e->w_root_pose = num_field(r, "reward.w_root_pose");
  e->w_root_vel = num_field(r, "reward.w_root_vel");
  e->w_force = num_field(r, "reward.w_force");
  e->w_height = num_field(r, "reward.w_height");
  e->k_pose = nonneg_field(r, "reward.k_pose");
  e->k_joint_vel = nonneg_field(r, "reward.k_joint_vel");
  e->k_ee = nonneg_field(r, "reward.k_end_effector");
  e->k_root_pose = nonneg_field(r, "reward.k_root_pose");
  e->k_root_vel = nonneg_field(r, "reward.k_root_vel");
  e->force_lambda = nonneg_field(r, "reward.force_lambda");
  e->height_lambda = nonneg_field(r, "reward.height_lambda");
  e->max_steps = (int)int_field(r, "episode.max_steps", 1, 100000000);
  e->max_root_pos_error = pos_field(r, "episode.max_root_pos_error");
  e->max_root_rot_error = pos_field(r, "episode.max_root_rot_error");
  e->joint_limit_margin = nonneg_field(r, "episode.joint_limit_margin");
  e->trunk_clearance = num_field(r, "episode.trunk_clearance");
  e->link_clearance = num_field(r, "episode.link_clearance");
  e->max_joint_vel = pos_field(r, "episode.max_joint_vel");
  /* optional (exports before it re-anchor the heading too, as their policies were trained) */
  const gj_value *epi = field(r, "episode", GJ_OBJECT);
  e->hold_heading_max_rad = gj_get(epi, "hold_heading_max_rad") ? nonneg_field(r, "episode.hold_heading_max_rad") : 0.0;
  e->hold_progress_max_m = gj_get(epi, "hold_progress_max_m") ? nonneg_field(r, "episode.hold_progress_max_m") : 0.0;
  e->anchor_phase = gj_get(epi, "anchor_phase") ? nonneg_field(r, "episode.anchor_phase") : 0.0;
  if (e->anchor_phase >= 1.0) die(EXIT_INPUT, "%s: field 'episode.anchor_phase' must be in [0, 1), got %g", g_json_path, e->anchor_phase);
  e->anchors_per_cycle = gj_get(epi, "anchors_per_cycle") ? (int)int_field(r, "episode.anchors_per_cycle", 1, 64) : 1;
  e->gait_gain = nonneg_field(r, "gait.gain");
  nums_field(r, "gait.mask", e->gait_mask, 3);
  e->gait_mass = pos_field(r, "gait.mass_kg");

  /* files */
  snprintf(e->scene, sizeof e->scene, "%s", str_field(r, "model.scene"));
  snprintf(e->model_dir, sizeof e->model_dir, "%s", str_field(r, "model.dir"));
  const gj_value *files = field(r, "model.files", GJ_ARRAY);
  if (files->n < 1 || files->n > MAX_FILES) die(EXIT_INPUT, "%s: model.files must list 1-%d files", json_path, MAX_FILES);
  e->nfiles = files->n;
  for (int i = 0; i < files->n; i++) {
    const gj_value *f = files->items[i];
    const gj_value *p = gj_get(f, "path"), *h = gj_get(f, "sha256");
    if (!p || !h || p->type != GJ_STRING || h->type != GJ_STRING || strlen(p->string) >= 512 || strlen(h->string) != 64)
      die(EXIT_INPUT, "%s: model.files[%d] needs a 'path' and a 64-digit 'sha256'", json_path, i);
    snprintf(e->file_rel[i], 512, "%s", p->string);
    snprintf(e->file_sha[i], 65, "%s", h->string);
  }
  e->nq = (int)int_field(r, "model.nq", 7, 1000);
  e->nv = (int)int_field(r, "model.nv", 6, 1000);
  e->nu = (int)int_field(r, "model.nu", NJ, 1000);
  e->nbody = (int)int_field(r, "model.nbody", 2, 10000);
  nums_field(r, "motion.trunk_com", e->trunk_com, 3);
  join_path(e->motion_path, sizeof e->motion_path, dir, str_field(r, "motion.file"));
  if (need_model) {
    char mh[65];
    if (!file_sha256(e->motion_path, mh)) die(EXIT_INPUT, "%s: motion file of the export not found", e->motion_path);
    if (strcmp(mh, str_field(r, "motion.sha256")))
      die(EXIT_INPUT, "%s: motion file differs from the exported one (sha256 mismatch)", e->motion_path);
  }
  (void)field(r, "env_config", GJ_OBJECT);
}

/* ------------------------------------------------------------------------------------- policy */
static void policy_act(const Export *e, const double *obs, double action[NJ], double *buf_a, double *buf_b) {
  double *x = buf_a, *y = buf_b;
  for (int i = 0; i < e->obs_dim; i++) {
    double v = (obs[i] - G.norm_mean[i]) / G.norm_std[i];
    x[i] = v < -e->norm_clip ? -e->norm_clip : v > e->norm_clip ? e->norm_clip : v;
  }
  for (int l = 0; l < e->nlayers; l++) {
    int nin = e->layer_in[l], nout = e->layer_out[l];
    const float *W = e->kernel[l], *b = e->bias[l];
    for (int j = 0; j < nout; j++) y[j] = b[j];
    for (int i = 0; i < nin; i++) {
      double xi = x[i];
      if (xi == 0.0) continue; /* ReLU zeros: exact skip */
      const float *row = W + (size_t)i * nout;
      for (int j = 0; j < nout; j++) y[j] += xi * row[j];
    }
    if (e->layer_relu[l])
      for (int j = 0; j < nout; j++) y[j] = y[j] > 0 ? y[j] : 0;
    double *t = x; x = y; y = t;
  }
  for (int j = 0; j < NJ; j++) action[j] = tanh(x[j]);
}

/* ------------------------------------------------------------------------------ robot and sim */
typedef struct {
  int qadr[NJ], dadr[NJ], act[NJ];
  int trunk, harness, handle, trunk_geom;
  double hip_pos[4][3], thigh_off[4][3], calf_off[4][3], foot_off[4][3];
  double trunk_half[3], handle_local[3], harness_com_local[3];
  double standing_height;
} Spec;

static int name2id(const mjModel *m, int type, const char *name, const char *what, const char *scene) {
  int id = mj_name2id(m, type, name);
  if (id < 0) die(EXIT_INPUT, "%s: the model has no %s named '%s' (does the scene match the export?)", scene, what, name);
  return id;
}

/* Foot-sphere centre (trunk frame) of leg l for its 3 joint angles: robot.foot_positions. */
static void leg_point(const Spec *s, int l, const double *q3, int to_foot, double out[3]) {
  double ca = cos(q3[0]), sa = sin(q3[0]), ch = cos(q3[1]), sh = sin(q3[1]), ck = cos(q3[2]), sk = sin(q3[2]);
  double lower[3];
  if (to_foot) {
    const double *f = s->foot_off[l];
    lower[0] = s->calf_off[l][0] + ck * f[0] + sk * f[2];
    lower[1] = s->calf_off[l][1] + f[1];
    lower[2] = s->calf_off[l][2] - sk * f[0] + ck * f[2];
  } else {
    memcpy(lower, s->calf_off[l], sizeof lower); /* the knee: calf body origin */
  }
  double leg[3] = {s->thigh_off[l][0] + ch * lower[0] + sh * lower[2], s->thigh_off[l][1] + lower[1],
                   s->thigh_off[l][2] - sh * lower[0] + ch * lower[2]};
  out[0] = s->hip_pos[l][0] + leg[0];
  out[1] = s->hip_pos[l][1] + ca * leg[1] - sa * leg[2];
  out[2] = s->hip_pos[l][2] + sa * leg[1] + ca * leg[2];
}

static void load_model(const Export *e, const char *scene, int check_files, Spec *s) {
  char path[4200];
  /* the scene and every file it includes must be the exported ones */
  if (check_files) {
    char dir[4096];
    snprintf(dir, sizeof dir, "%s", scene);
    char *slash = strrchr(dir, '/');
    if (slash) *slash = '\0'; else snprintf(dir, sizeof dir, ".");
    for (int i = 0; i < e->nfiles; i++) {
      char hex[65];
      join_path(path, sizeof path, dir, e->file_rel[i]);
      if (!file_sha256(path, hex)) die(EXIT_INPUT, "%s: model file of the export not found", path);
      if (strcmp(hex, e->file_sha[i]))
        die(EXIT_INPUT, "%s: model file changed since the export (sha256 mismatch)", path);
    }
  }
  char err[1000] = "";
  G.m = mj_loadXML(scene, NULL, err, sizeof err);
  if (!G.m) die(EXIT_INPUT, "%s: MuJoCo could not load the scene: %s", scene, err);
  mjModel *m = G.m;
  if (m->nq != e->nq || m->nv != e->nv || m->nu != e->nu || m->nbody != e->nbody)
    die(EXIT_INPUT, "%s: model sizes (nq %d, nv %d, nu %d, nbody %d) differ from the export's", scene, (int)m->nq,
        (int)m->nv, (int)m->nu, (int)m->nbody);
  if (e->n_reset_qpos != m->nq) die(EXIT_INPUT, "%s: control.reset_qpos has %d values, the model nq = %d", g_json_path, e->n_reset_qpos, (int)m->nq);
  if (m->njnt < 1 || m->jnt_type[0] != mjJNT_FREE || m->jnt_qposadr[0] != 0)
    die(EXIT_INPUT, "%s: the first joint must be the trunk's free joint", scene);
  m->opt.timestep = e->sim_dt;
  for (int j = 0; j < NJ; j++) {
    int jid = name2id(m, mjOBJ_JOINT, e->joint_names[j], "joint", scene);
    s->qadr[j] = m->jnt_qposadr[jid];
    s->dadr[j] = m->jnt_dofadr[jid];
    s->act[j] = -1;
    for (int a = 0; a < m->nu; a++)
      if (m->actuator_trntype[a] == mjTRN_JOINT && m->actuator_trnid[2 * a] == jid) s->act[j] = a;
    if (s->act[j] < 0) die(EXIT_INPUT, "%s: no actuator drives joint '%s'", scene, e->joint_names[j]);
    if (fabs(m->jnt_range[2 * jid] - e->lower[j]) > 1e-9 || fabs(m->jnt_range[2 * jid + 1] - e->upper[j]) > 1e-9)
      die(EXIT_INPUT, "%s: joint '%s' range differs from the export's", scene, e->joint_names[j]);
  }
  s->trunk = name2id(m, mjOBJ_BODY, e->trunk_body, "body", scene);
  s->harness = name2id(m, mjOBJ_BODY, e->harness_body, "body", scene);
  s->handle = name2id(m, mjOBJ_SITE, e->handle_site, "site", scene);
  s->trunk_geom = name2id(m, mjOBJ_GEOM, e->trunk_geom, "geom", scene);
  if (m->body_parentid[s->harness] != s->trunk || m->site_bodyid[s->handle] != s->harness)
    die(EXIT_INPUT, "%s: the harness must be a child of the trunk and hold the handle site", scene);
  for (int k = 0; k < 3; k++)
    if (m->body_pos[3 * s->harness + k] != 0) die(EXIT_INPUT, "%s: the harness body must sit at the trunk origin", scene);
  for (int k = 0; k < 3; k++) {
    s->trunk_half[k] = m->geom_size[3 * s->trunk_geom + k];
    s->handle_local[k] = f32(m->site_pos[3 * s->handle + k]);
    s->harness_com_local[k] = f32(m->body_ipos[3 * s->harness + k]);
  }
  for (int l = 0; l < 4; l++) {
    int h = name2id(m, mjOBJ_BODY, e->hip[l], "body", scene), t = name2id(m, mjOBJ_BODY, e->thigh[l], "body", scene);
    int c = name2id(m, mjOBJ_BODY, e->calf[l], "body", scene), f = name2id(m, mjOBJ_BODY, e->foot[l], "body", scene);
    for (int k = 0; k < 3; k++) {
      s->hip_pos[l][k] = m->body_pos[3 * h + k];
      s->thigh_off[l][k] = m->body_pos[3 * t + k];
      s->calf_off[l][k] = m->body_pos[3 * c + k];
      s->foot_off[l][k] = m->body_pos[3 * f + k];
    }
  }
  double zsum = 0;
  for (int l = 0; l < 4; l++) {
    double p[3];
    leg_point(s, l, e->default_pose + 3 * l, 1, p);
    zsum += p[2];
  }
  s->standing_height = -zsum / 4 + e->foot_radius;
  G.d = mj_makeData(m);
  if (!G.d) die(1, "MuJoCo could not allocate mjData");
}

static void sensor(const Spec *s, const double *qpos, const double *qvel, double out[NSENS]) {
  for (int j = 0; j < NJ; j++) out[j] = qpos[s->qadr[j]];
  const double *q = qpos + 3;
  double w = q[0], x = q[1], y = q[2], z = q[3];
  out[12] = atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y));
  double sp = 2 * (w * y - z * x);
  out[13] = asin(sp < -1 ? -1 : sp > 1 ? 1 : sp);
  out[14] = qvel[3]; /* free-joint angular velocity is in the body frame */
  out[15] = qvel[4];
}

static int physics_ok(const mjModel *m, const mjData *d, double max_vel) {
  for (int i = 0; i < m->nq; i++) if (!isfinite(d->qpos[i])) return 0;
  for (int i = 0; i < m->nv; i++) if (!isfinite(d->qvel[i]) || fabs(d->qvel[i]) > max_vel) return 0;
  return 1;
}

/* GuideDogEnv._settle: PD on the default pose for warmup_s, then to the origin at rest. */
static double settle(const Export *e, const Spec *s) {
  mjModel *m = G.m;
  mjData *d = G.d;
  mj_resetData(m, d);
  if (m->nkey) mju_copy(d->qpos, m->key_qpos, m->nq);
  for (int j = 0; j < NJ; j++) d->qpos[s->qadr[j]] = e->default_pose[j];
  d->qpos[2] = s->standing_height;
  mj_forward(m, d);
  int n = (int)nearbyint(e->warmup_s / m->opt.timestep);
  for (int i = 0; i < n; i++) {
    for (int j = 0; j < NJ; j++) {
      double tau = e->kp[j] * (e->default_pose[j] - d->qpos[s->qadr[j]]) - e->kd[j] * d->qvel[s->dadr[j]];
      d->ctrl[s->act[j]] = fmin(fmax(tau, -e->torque_limit), e->torque_limit);
    }
    mj_step(m, d);
  }
  d->qpos[0] = d->qpos[1] = 0;
  mju_zero(d->qvel, m->nv);
  /* the env starts every episode from this state in float32 (mjx.put_data) */
  for (int i = 0; i < m->nq; i++) d->qpos[i] = f32(d->qpos[i]);
  mj_forward(m, d);
  double diff = 0;
  for (int i = 0; i < m->nq; i++) diff = fmax(diff, fabs(d->qpos[i] - e->reset_qpos[i]));
  return diff;
}

/* ------------------------------------------------------------------------------- gait force */
typedef struct {
  int n;            /* samples at the control rate */
  double *force;    /* (n, 3) N, heading frame (fore-aft, lateral, vertical) */
  double mass, gain, mask[3];
} Gait;

static int cmp_double(const void *a, const void *b) {
  double x = *(const double *)a, y = *(const double *)b;
  return (x > y) - (x < y);
}

/* The project's gait CSV (gait/io.py load_gait_csv), resampled to the control rate as
 * gait/dsp.py resample: Blackman windowed-sinc low-pass at 0.4 fs_out (zero-phase, reflect-padded)
 * when decimating, then linear interpolation at k / fs_out. */
static void load_gait(const char *path, double ctrl_dt, Gait *g) {
  size_t len;
  char *text = read_file(path, &len, 1u << 30, "gait recording");
  static const char *need[5] = {"time", "fore_aft", "lateral", "vertical", "treadmill_speed"};
  int col[5] = {-1, -1, -1, -1, -1}, ncols = 0;
  char *save = NULL;
  char *line = strtok_r(text, "\n", &save);
  while (line && strspn(line, " \t\r") == strlen(line)) line = strtok_r(NULL, "\n", &save);
  if (!line) { free(text); die(EXIT_INPUT, "%s: empty file (no header, no rows)", path); }
  {
    char *hs = NULL;
    for (char *h = strtok_r(line, ",", &hs); h; h = strtok_r(NULL, ",", &hs), ncols++) {
      while (*h == ' ' || *h == '"') h++;
      size_t k = strlen(h);
      while (k && (h[k - 1] == ' ' || h[k - 1] == '\r' || h[k - 1] == '"')) h[--k] = '\0';
      for (int c = 0; c < 5; c++) if (!strcmp(h, need[c]) && col[c] < 0) col[c] = ncols;
    }
    for (int c = 0; c < 5; c++)
      if (col[c] < 0) { free(text); die(EXIT_INPUT, "%s: missing column %s (expected time,fore_aft,lateral,vertical,treadmill_speed)", path, need[c]); }
  }
  size_t cap = 4096, n = 0;
  double *data = malloc(cap * 5 * sizeof(double));
  if (!data) { free(text); die(1, "out of memory"); }
  double *vals = xcalloc((size_t)ncols, sizeof(double));
  for (line = strtok_r(NULL, "\n", &save); line; line = strtok_r(NULL, "\n", &save)) {
    if (strspn(line, " \t\r") == strlen(line)) continue;
    int k = 0;
    char *p = line;
    for (;;) {
      char *end;
      errno = 0;
      double v = strtod(p, &end);
      while (*end == ' ' || *end == '\r' || *end == '\t') end++;
      if (end == p || (*end != ',' && *end != '\0') || k >= ncols) {
        free(text); free(data); free(vals);
        die(EXIT_INPUT, "%s: data row %zu is malformed (expected %d numeric fields)", path, n + 1, ncols);
      }
      if (!isfinite(v)) { free(text); free(data); free(vals); die(EXIT_INPUT, "%s: NaN or inf at data row %zu", path, n + 1); }
      vals[k++] = v;
      if (*end == '\0') break;
      p = end + 1;
    }
    if (k != ncols) { free(text); free(data); free(vals); die(EXIT_INPUT, "%s: data row %zu has %d fields, header has %d", path, n + 1, k, ncols); }
    if (n == cap) {
      double *t = realloc(data, (cap *= 2) * 5 * sizeof(double));
      if (!t) { free(text); free(data); free(vals); die(1, "out of memory"); }
      data = t;
    }
    for (int c = 0; c < 5; c++) data[5 * n + c] = vals[col[c]];
    n++;
  }
  free(vals);
  free(text);
  if (n < 2) { free(data); die(EXIT_INPUT, "%s: need at least 2 samples", path); }
  /* strictly increasing, uniform time (gait/io.py check_time) */
  double *dts = xcalloc(n - 1, sizeof(double));
  for (size_t i = 0; i + 1 < n; i++) {
    dts[i] = data[5 * (i + 1)] - data[5 * i];
    if (dts[i] <= 0) { free(dts); free(data); die(EXIT_INPUT, "%s: non-monotonic time at data row %zu", path, i + 2); }
  }
  double *sorted = xcalloc(n - 1, sizeof(double));
  memcpy(sorted, dts, (n - 1) * sizeof(double));
  qsort(sorted, n - 1, sizeof(double), cmp_double);
  size_t h = (n - 1) / 2;
  double med = (n - 1) % 2 ? sorted[h] : 0.5 * (sorted[h - 1] + sorted[h]);
  free(sorted);
  for (size_t i = 0; i + 1 < n; i++)
    if (fabs(dts[i] - med) > 0.01 * med + 1e-6) { free(dts); free(data); die(EXIT_INPUT, "%s: non-uniform sampling", path); }
  free(dts);
  double fs_in = 1.0 / med, fs_out = 1.0 / ctrl_dt;
  /* unit checks of load_gait_csv */
  double mean[3] = {0, 0, 0}, sq = 0;
  for (size_t i = 0; i < n; i++)
    for (int c = 0; c < 3; c++) { mean[c] += data[5 * i + 1 + c]; sq += data[5 * i + 1 + c] * data[5 * i + 1 + c]; }
  for (int c = 0; c < 3; c++)
    if (fabs(mean[c] / n) > 1.5) { free(data); die(EXIT_INPUT, "%s: unknown units: mean acceleration is not ~0 (expected m/s^2 with gravity removed)", path); }
  if (sqrt(sq / (3.0 * n)) > 30.0) { free(data); die(EXIT_INPUT, "%s: unknown units: RMS acceleration above 30 (expected m/s^2)", path); }
  for (size_t i = 0; i < n; i++)
    if (data[5 * i + 4] < 0 || data[5 * i + 4] > 5) { free(data); die(EXIT_INPUT, "%s: unknown units: treadmill_speed outside 0-5 (expected m/s)", path); }
  /* FIR taps (dsp.fir_lowpass) */
  int decimate = fs_out < fs_in, M = 1;
  double *taps = NULL;
  if (decimate) {
    double cutoff = 0.4 * fs_out;
    M = (int)ceil(5.5 * fs_in / (0.2 * cutoff)) | 1;
    if (M < 31) M = 31;
    if (M > 1001) M = 1001;
    if ((size_t)M > n) { free(data); die(EXIT_INPUT, "%s: recording too short to resample (%zu samples, need %d)", path, n, M); }
    taps = xcalloc((size_t)M, sizeof(double));
    double sum = 0;
    for (int i = 0; i < M; i++) {
      double x = 2 * cutoff / fs_in * (i - (M - 1) / 2.0);
      double sinc = x == 0 ? 1.0 : sin(M_PI * x) / (M_PI * x);
      double win = 0.42 - 0.5 * cos(2 * M_PI * i / (M - 1)) + 0.08 * cos(4 * M_PI * i / (M - 1));
      taps[i] = sinc * win;
      sum += taps[i];
    }
    for (int i = 0; i < M; i++) taps[i] /= sum;
  }
  int half = (M - 1) / 2;
  long pad = half < (long)n - 1 ? half : (long)n - 1;
  double t_last = (n - 1) / fs_in;
  int n_out = (int)floor(t_last * fs_out + 1e-9) + 1;
  g->n = n_out;
  G.gait_force = xcalloc((size_t)n_out * 3, sizeof(double));
  g->force = G.gait_force;
  for (int k = 0; k < n_out; k++) {
    double t = k / fs_out, x = t * fs_in;
    long j = (long)floor(x);
    if (j > (long)n - 2) j = (long)n - 2;
    if (j < 0) j = 0;
    double w = x - j;
    if (w > 1) w = 1;
    for (int c = 0; c < 3; c++) {
      double v[2];
      for (int e2 = 0; e2 < 2; e2++) {
        long i = j + e2;
        if (!decimate) { v[e2] = data[5 * i + 1 + c]; continue; }
        double acc = 0;
        for (int mm = 0; mm < M; mm++) {
          long src = i - half + mm; /* original index, reflect-padded by `pad`, zero beyond */
          if (src < -pad || src > (long)n - 1 + pad) continue;
          if (src < 0) src = -src;
          if (src > (long)n - 1) src = 2 * ((long)n - 1) - src;
          acc += taps[mm] * data[5 * src + 1 + c];
        }
        v[e2] = acc;
      }
      double a = v[0] + w * (v[1] - v[0]);
      g->force[3 * k + c] = g->gain * g->mass * a * g->mask[c];
    }
  }
  free(taps);
  free(data);
}

/* --------------------------------------------------------------------------- the episode loop */
typedef struct {
  double robot_xy[2], clip_xy[2], dyaw;
  double cycle;
} Anchor;

typedef struct {
  const Export *e;
  const Spec *s;
  const Clip *c;
  double t0;
  Anchor anchor;
  double filt_x[2][NJ], filt_y[2][NJ], prev_target[NJ];
  double action_hist[16][NJ], sensor_hist[16][NSENS];
  double *ring;
  int ring_len, steps;
  double ref_torque[NJ], ref_height;
} Episode;

/* GuideDogEnv._anchor_cycle: the anchor period t is in (it changes each time the clip's phase
   passes anchor_phase + k / anchors_per_cycle). */
static double anchor_cycle(const Episode *ep, double t) {
  return floor((t / ep->c->duration - ep->e->anchor_phase) * ep->e->anchors_per_cycle);
}

static void set_anchor(Episode *ep, const double *qpos, double t) {
  RefFrame f;
  frame_at(ep->c, t, &f);
  ep->anchor.cycle = anchor_cycle(ep, t);
  ep->anchor.robot_xy[0] = qpos[0];
  ep->anchor.robot_xy[1] = qpos[1];
  ep->anchor.clip_xy[0] = f.pos[0];
  ep->anchor.clip_xy[1] = f.pos[1];
  ep->anchor.dyaw = q_yaw(qpos + 3) - q_yaw(f.quat);
}

/* GuideDogEnv.reference: the clip at t in world coordinates (anchored). */
static void reference(const Episode *ep, double t, RefFrame *r) {
  frame_at(ep->c, t, r);
  const Anchor *a = &ep->anchor;
  double d[2] = {r->pos[0] - a->clip_xy[0], r->pos[1] - a->clip_xy[1]}, xy[2], turn[4], v[3];
  rot_z(a->dyaw, d, xy);
  r->pos[0] = a->robot_xy[0] + xy[0];
  r->pos[1] = a->robot_xy[1] + xy[1];
  q_from_yaw(a->dyaw, turn);
  q_mul(turn, r->quat, r->quat);
  q_rotate(turn, r->lin_vel, v); memcpy(r->lin_vel, v, sizeof v);
  q_rotate(turn, r->ang_vel, v); memcpy(r->ang_vel, v, sizeof v);
}

static void observation(const Episode *ep, const double *qpos, double t, double *obs) {
  const Export *e = ep->e;
  int H = e->history, o = 0;
  for (int h = 0; h < H; h++) for (int j = 0; j < NJ; j++) obs[o++] = ep->sensor_hist[h][j];
  for (int h = 0; h < H; h++) for (int j = 0; j < 4; j++) obs[o++] = ep->sensor_hist[h][NJ + j];
  for (int h = 0; h < H; h++) for (int j = 0; j < NJ; j++) obs[o++] = ep->action_hist[h][j];
  RefFrame now, fut;
  reference(ep, t, &now);
  double inv[4];
  q_from_yaw(-q_yaw(qpos + 3), inv);
  for (int i = 0; i < e->n_future; i++) {
    reference(ep, t + e->future[i] * e->ctrl_dt, &fut);
    double d[3] = {fut.pos[0] - now.pos[0], fut.pos[1] - now.pos[1], fut.pos[2] - now.pos[2]}, rel[3], rot[4];
    q_rotate(inv, d, rel);
    q_mul(inv, fut.quat, rot);
    q_standardize(rot);
    for (int k = 0; k < 3; k++) obs[o++] = rel[k];
    for (int k = 0; k < 4; k++) obs[o++] = rot[k];
    for (int k = 0; k < NJ; k++) obs[o++] = fut.joints[k];
  }
  /* optional extra inputs (classifier output, feedback command): zero, as the env gives them with
   * no agent writing the classifier and no feedback force */
  while (o < e->obs_dim) obs[o++] = 0.0;
}

static void episode_reset(Episode *ep, double t0) {
  const Export *e = ep->e;
  mjData *d = G.d;
  ep->t0 = t0;
  ep->steps = 0;
  double sens[NSENS];
  sensor(ep->s, d->qpos, d->qvel, sens);
  set_anchor(ep, d->qpos, t0);
  for (int j = 0; j < NJ; j++) {
    double q = d->qpos[ep->s->qadr[j]];
    ep->filt_x[0][j] = ep->filt_x[1][j] = ep->filt_y[0][j] = ep->filt_y[1][j] = q;
    ep->prev_target[j] = q;
    for (int h = 0; h < e->history; h++) ep->action_hist[h][j] = e->default_pose[j];
    ep->ref_torque[j] = fmin(fmax(e->kp[j] * (e->default_pose[j] - q), -e->torque_limit), e->torque_limit);
  }
  for (int h = 0; h < e->history; h++) memcpy(ep->sensor_hist[h], sens, sizeof sens);
  for (int i = 0; i < ep->ring_len; i++) memcpy(ep->ring + NSENS * i, sens, sizeof sens);
  ep->ref_height = d->qpos[2];
}

enum { T_POSE, T_JOINT_VEL, T_EE, T_ROOT_POSE, T_ROOT_VEL, T_FORCE, T_HEIGHT, NTERMS };
static const char *TERM_NAMES[NTERMS] = {"pose", "joint_vel", "end_effector", "root_pose", "root_vel", "force", "height"};
enum { F_CONTACT, F_ROOT_POS, F_ROOT_ROT, F_JOINT_LIMIT, F_UNSTABLE, NFAIL };
static const char *FAIL_NAMES[NFAIL] = {"contact", "root_pos", "root_rot", "joint_limit", "unstable"};

typedef struct {
  double reward, terms[NTERMS], forward_speed, torque[NJ], handle_force[3];
  int fail[NFAIL], failed;
} StepOut;

static void reward_terms(const Episode *ep, const double *qpos, const double *qvel, const RefFrame *ref,
                         const double torque[NJ], double terms[NTERMS]) {
  const Export *e = ep->e;
  const Spec *s = ep->s;
  double ep_pose = 0, ep_vel = 0;
  for (int j = 0; j < NJ; j++) {
    double dq = qpos[s->qadr[j]] - ref->joints[j], dv = qvel[s->dadr[j]] - ref->joint_vel[j];
    ep_pose += dq * dq;
    ep_vel += dv * dv;
  }
  double q[NJ];
  for (int j = 0; j < NJ; j++) q[j] = qpos[s->qadr[j]];
  double dxy = 0, dz = 0;
  for (int l = 0; l < 4; l++) {
    double f[3], fr[3], fw[3], frw[3];
    leg_point(s, l, q + 3 * l, 1, f);
    leg_point(s, l, ref->joints + 3 * l, 1, fr);
    q_rotate(qpos + 3, f, fw);
    q_rotate(ref->quat, fr, frw);
    dxy += (f[0] - fr[0]) * (f[0] - fr[0]) + (f[1] - fr[1]) * (f[1] - fr[1]);
    double z = (qpos[2] + fw[2]) - (ref->pos[2] + frw[2]);
    dz += z * z;
  }
  double dp = 0;
  for (int k = 0; k < 3; k++) dp += (qpos[k] - ref->pos[k]) * (qpos[k] - ref->pos[k]);
  double theta = q_angle_between(qpos + 3, ref->quat);
  double w_world[3], dv = 0, dw = 0;
  q_rotate(qpos + 3, qvel + 3, w_world);
  for (int k = 0; k < 3; k++) {
    dv += (qvel[k] - ref->lin_vel[k]) * (qvel[k] - ref->lin_vel[k]);
    dw += (w_world[k] - ref->ang_vel[k]) * (w_world[k] - ref->ang_vel[k]);
  }
  double dt2 = 0;
  for (int j = 0; j < NJ; j++) dt2 += (ep->ref_torque[j] - torque[j]) * (ep->ref_torque[j] - torque[j]);
  double dh = ep->ref_height - qpos[2];
  terms[T_POSE] = exp(-e->k_pose * ep_pose);
  terms[T_JOINT_VEL] = exp(-e->k_joint_vel * ep_vel);
  terms[T_EE] = exp(-e->k_ee * (dxy + 3.0 * dz));
  terms[T_ROOT_POSE] = exp(-e->k_root_pose * (dp + 0.5 * theta * theta));
  terms[T_ROOT_VEL] = exp(-e->k_root_vel * (dv + 0.1 * dw));
  terms[T_FORCE] = exp(-e->force_lambda * dt2);
  terms[T_HEIGHT] = exp(-e->height_lambda * dh * dh);
}

/* One control step (GuideDogEnv.step without auto-reset). */
static void episode_step(Episode *ep, const double action[NJ], const Gait *gait, int gait_index, StepOut *out) {
  const Export *e = ep->e;
  const Spec *s = ep->s;
  mjModel *m = G.m;
  mjData *d = G.d;
  memset(out, 0, sizeof *out);
  /* 1. handle force for this control step (zero-order hold), as a wrench at the harness COM */
  double yaw = q_yaw(d->qpos + 3);
  mju_zero(d->xfrc_applied, 6 * m->nbody);
  if (gait) {
    const double *fh = gait->force + 3 * (gait_index % gait->n);
    double c = cos(yaw), sn = sin(yaw);
    double f[3] = {c * fh[0] - sn * fh[1], sn * fh[0] + c * fh[1], fh[2]}, arm_l[3], arm[3], tq[3];
    for (int k = 0; k < 3; k++) arm_l[k] = s->handle_local[k] - s->harness_com_local[k];
    q_rotate(d->qpos + 3, arm_l, arm);
    cross(arm, f, tq);
    for (int k = 0; k < 3; k++) {
      d->xfrc_applied[6 * s->harness + k] = f[k];
      d->xfrc_applied[6 * s->harness + 3 + k] = tq[k];
      out->handle_force[k] = f[k];
    }
  }
  /* 2. action -> target -> filter; substeps of interpolation + PD */
  double target[NJ], q_new[NJ];
  for (int j = 0; j < NJ; j++) {
    double a = fmin(fmax(action[j], -e->act_clip), e->act_clip);
    target[j] = e->act_offset[j] + a * e->act_scale[j];
    q_new[j] = e->fb[0] * target[j] + e->fb[1] * ep->filt_x[0][j] + e->fb[2] * ep->filt_x[1][j]
               - e->fa[1] * ep->filt_y[0][j] - e->fa[2] * ep->filt_y[1][j];
    ep->filt_x[1][j] = ep->filt_x[0][j]; ep->filt_x[0][j] = target[j];
    ep->filt_y[1][j] = ep->filt_y[0][j]; ep->filt_y[0][j] = q_new[j];
  }
  int unstable = 0;
  int bad0 = d->warning[mjWARN_BADQACC].number + d->warning[mjWARN_BADQPOS].number + d->warning[mjWARN_BADQVEL].number;
  for (int i = 0; i < e->n_substeps && !unstable; i++) {
    double alpha = (i + 1.0) / e->n_substeps;
    for (int j = 0; j < NJ; j++) {
      double q = d->qpos[s->qadr[j]], qd = d->qvel[s->dadr[j]];
      double qs = ep->prev_target[j] + alpha * (q_new[j] - ep->prev_target[j]);
      qs = fmin(fmax(qs, e->lower[j]), e->upper[j]);
      qs = fmin(fmax(qs, q - e->max_target_delta), q + e->max_target_delta);
      double tau = e->kp[j] * (qs - q) - e->kd[j] * qd; /* x motor strength 1 (no randomisation) */
      tau = fmin(fmax(tau, -e->torque_limit), e->torque_limit);
      d->ctrl[s->act[j]] = tau;
      out->torque[j] += tau / e->n_substeps;
    }
    mj_step(m, d);
    int bad = d->warning[mjWARN_BADQACC].number + d->warning[mjWARN_BADQPOS].number + d->warning[mjWARN_BADQVEL].number;
    unstable = bad != bad0 || !physics_ok(m, d, e->max_joint_vel);
    memmove(ep->ring + NSENS, ep->ring, sizeof(double) * NSENS * (ep->ring_len - 1));
    sensor(s, d->qpos, d->qvel, ep->ring);
  }
  memcpy(ep->prev_target, q_new, sizeof q_new);
  const double *qpos = d->qpos, *qvel = d->qvel;
  /* 4. reference, re-anchored at each of the cycle's anchor phases (anchor_phase + k / anchors_per_cycle) */
  ep->steps++;
  double t = ep->t0 + ep->steps * e->ctrl_dt;
  if (anchor_cycle(ep, t) > ep->anchor.cycle) {
    double held = ep->anchor.dyaw; /* not turning here: the reference heading offset goes on */
    RefFrame old;
    reference(ep, t, &old); /* under the anchor before this one */
    set_anchor(ep, qpos, t);
    if (e->hold_progress_max_m > 0) { /* GuideDogEnv.step: keep up to the bound of the lead along the heading */
      double yaw = q_yaw(old.quat), along[2] = {cos(yaw), sin(yaw)}, h = e->hold_progress_max_m;
      double lead = (old.pos[0] - qpos[0]) * along[0] + (old.pos[1] - qpos[1]) * along[1];
      lead = lead > h ? h : (lead < -h ? -h : lead);
      ep->anchor.robot_xy[0] += lead * along[0];
      ep->anchor.robot_xy[1] += lead * along[1];
    }
    if (e->hold_heading_max_rad > 0) { /* GuideDogEnv.step: keep up to the bound of the error */
      double err = held - ep->anchor.dyaw, h = e->hold_heading_max_rad;
      err = atan2(sin(err), cos(err));
      ep->anchor.dyaw += err > h ? h : (err < -h ? -h : err);
    }
  }
  RefFrame ref;
  reference(ep, t, &ref);
  /* 5. reward */
  reward_terms(ep, qpos, qvel, &ref, out->torque, out->terms);
  out->reward = e->w_pose * out->terms[T_POSE] + e->w_joint_vel * out->terms[T_JOINT_VEL] + e->w_ee * out->terms[T_EE]
                + e->w_root_pose * out->terms[T_ROOT_POSE] + e->w_root_vel * out->terms[T_ROOT_VEL]
                + e->w_force * out->terms[T_FORCE] + e->w_height * out->terms[T_HEIGHT];
  /* 6. termination */
  double min_corner = INFINITY, min_knee = INFINITY;
  for (int i = 0; i < 8; i++) {
    double p[3] = {(i & 4 ? 1 : -1) * s->trunk_half[0], (i & 2 ? 1 : -1) * s->trunk_half[1], (i & 1 ? 1 : -1) * s->trunk_half[2]}, w[3];
    q_rotate(qpos + 3, p, w);
    min_corner = fmin(min_corner, qpos[2] + w[2]);
  }
  int beyond = 0;
  for (int l = 0; l < 4; l++) {
    double q3[3] = {qpos[s->qadr[3 * l]], qpos[s->qadr[3 * l + 1]], qpos[s->qadr[3 * l + 2]]}, k[3], w[3];
    leg_point(s, l, q3, 0, k);
    q_rotate(qpos + 3, k, w);
    min_knee = fmin(min_knee, qpos[2] + w[2]);
  }
  for (int j = 0; j < NJ; j++) {
    double q = qpos[s->qadr[j]];
    if (q < e->lower[j] - e->joint_limit_margin || q > e->upper[j] + e->joint_limit_margin) beyond = 1;
  }
  double dp[3] = {qpos[0] - ref.pos[0], qpos[1] - ref.pos[1], qpos[2] - ref.pos[2]};
  out->fail[F_CONTACT] = min_corner < e->trunk_clearance || min_knee < e->link_clearance;
  out->fail[F_ROOT_POS] = sqrt(dp[0] * dp[0] + dp[1] * dp[1] + dp[2] * dp[2]) > e->max_root_pos_error;
  out->fail[F_ROOT_ROT] = q_angle_between(qpos + 3, ref.quat) > e->max_root_rot_error;
  out->fail[F_JOINT_LIMIT] = beyond;
  out->fail[F_UNSTABLE] = unstable;
  for (int i = 0; i < NFAIL; i++) out->failed |= out->fail[i];
  if (unstable || !isfinite(out->reward)) {
    out->reward = 0;
    for (int i = 0; i < NTERMS; i++) out->terms[i] = 0;
  }
  out->forward_speed = qvel[0] * cos(yaw) + qvel[1] * sin(yaw);
  /* 7. feedback references track the present (no feedback force), histories */
  memcpy(ep->ref_torque, out->torque, sizeof out->torque);
  ep->ref_height = qpos[2];
  double x = e->latency / e->sim_dt, hi = ep->ring_len - 1.001;
  x = x < 0 ? 0 : x > hi ? hi : x;
  int i0 = (int)floor(x);
  double w = x - i0, delayed[NSENS];
  for (int k = 0; k < NSENS; k++) delayed[k] = (1 - w) * ep->ring[NSENS * i0 + k] + w * ep->ring[NSENS * (i0 + 1) + k];
  for (int h = e->history - 1; h > 0; h--) {
    memcpy(ep->action_hist[h], ep->action_hist[h - 1], sizeof ep->action_hist[0]);
    memcpy(ep->sensor_hist[h], ep->sensor_hist[h - 1], sizeof ep->sensor_hist[0]);
  }
  memcpy(ep->action_hist[0], target, sizeof target);
  memcpy(ep->sensor_hist[0], delayed, sizeof delayed);
}

/* ------------------------------------------------------------------------------------- main */
static void usage(FILE *f) {
  fputs("usage: guidedog_deploy --export DIR [--steps N] [--start-phase S] [--model SCENE]\n"
        "         [--gait CSV [--mass KG] [--gain G] [--mask FX,FY,FZ] [--gait-start S]]\n"
        "         [--csv OUT] [--obs-out OUT] [--actions-out OUT] [--json] [--quiet]\n"
        "       guidedog_deploy --export DIR --policy-test OBS_FILE --actions-out OUT\n", f);
}

static double parse_num(const char *flag, const char *s) {
  char *end;
  errno = 0;
  double v = strtod(s, &end);
  if (end == s || *end || errno || !isfinite(v)) die(EXIT_INPUT, "%s: '%s' is not a number", flag, s);
  return v;
}

static void write_row(FILE *f, const double *x, int n) {
  for (int i = 0; i < n; i++) fprintf(f, i ? ",%.9g" : "%.9g", x[i]);
  fputc('\n', f);
}

static double now_s(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return ts.tv_sec + 1e-9 * ts.tv_nsec;
}

static int policy_test(const Export *e, const char *obs_path, const char *out_path) {
  size_t len;
  char *text = read_file(obs_path, &len, 1u << 30, "observation file");
  FILE *out = open_output(out_path);
  double *obs = xcalloc((size_t)e->obs_dim, sizeof(double));
  double *ba = xcalloc((size_t)e->max_width, sizeof(double)), *bb = xcalloc((size_t)e->max_width, sizeof(double));
  int row = 0;
  char *save = NULL;
  for (char *line = strtok_r(text, "\n", &save); line; line = strtok_r(NULL, "\n", &save)) {
    if (strspn(line, " \t\r,") == strlen(line)) continue;
    row++;
    int k = 0;
    char *p = line;
    for (;;) {
      while (*p == ' ' || *p == '\t' || *p == ',' || *p == '\r') p++;
      if (!*p) break;
      char *end;
      double v = strtod(p, &end);
      if (end == p || !isfinite(v) || k >= e->obs_dim) {
        free(text); free(obs); free(ba); free(bb);
        die(EXIT_INPUT, "%s: line %d is not %d finite numbers", obs_path, row, e->obs_dim);
      }
      obs[k++] = v;
      p = end;
    }
    if (k != e->obs_dim) { free(text); free(obs); free(ba); free(bb); die(EXIT_INPUT, "%s: line %d has %d values, expected %d", obs_path, row, k, e->obs_dim); }
    double a[NJ];
    policy_act(e, obs, a, ba, bb);
    write_row(out, a, NJ);
  }
  free(text); free(obs); free(ba); free(bb);
  if (!row) die(EXIT_INPUT, "%s: no observations", obs_path);
  commit_outputs();
  return row;
}

int main(int argc, char **argv) {
  const char *export_dir = NULL, *model = NULL, *gait_path = NULL, *csv = NULL, *obs_out = NULL, *act_out = NULL, *ptest = NULL;
  long steps = -1;
  double start_phase = 0, mass = -1, gain = -1, gait_start = 0, mask[3] = {-1, -1, -1};
  int json = 0, quiet = 0;
  mju_user_warning = mj_warning_handler;
  mju_user_error = mj_error_handler;
  for (int i = 1; i < argc; i++) {
    const char *a = argv[i];
    if (!strcmp(a, "--help") || !strcmp(a, "-h")) { usage(stdout); return 0; }
    if (!strcmp(a, "--json")) { json = 1; continue; }
    if (!strcmp(a, "--quiet")) { quiet = 1; continue; }
    if (i + 1 >= argc) { usage(stderr); die(EXIT_INPUT, "%s needs a value", a); }
    const char *v = argv[++i];
    if (!strcmp(a, "--export")) export_dir = v;
    else if (!strcmp(a, "--model")) model = v;
    else if (!strcmp(a, "--gait")) gait_path = v;
    else if (!strcmp(a, "--csv")) csv = v;
    else if (!strcmp(a, "--obs-out")) obs_out = v;
    else if (!strcmp(a, "--actions-out")) act_out = v;
    else if (!strcmp(a, "--policy-test")) ptest = v;
    else if (!strcmp(a, "--steps")) {
      double x = parse_num(a, v);
      if (x < 1 || x > 1e8 || x != floor(x)) die(EXIT_INPUT, "--steps: must be a positive integer, got %s", v);
      steps = (long)x;
    } else if (!strcmp(a, "--start-phase")) {
      start_phase = parse_num(a, v);
      if (start_phase < 0) die(EXIT_INPUT, "--start-phase: must be >= 0 s");
    } else if (!strcmp(a, "--mass")) {
      mass = parse_num(a, v);
      if (mass <= 0) die(EXIT_INPUT, "--mass: must be > 0 kg");
    } else if (!strcmp(a, "--gain")) {
      gain = parse_num(a, v);
      if (gain < 0) die(EXIT_INPUT, "--gain: must be >= 0");
    } else if (!strcmp(a, "--gait-start")) {
      gait_start = parse_num(a, v);
      if (gait_start < 0) die(EXIT_INPUT, "--gait-start: must be >= 0 s");
    } else if (!strcmp(a, "--mask")) {
      if (sscanf(v, "%lf,%lf,%lf", &mask[0], &mask[1], &mask[2]) != 3 || !isfinite(mask[0] + mask[1] + mask[2]))
        die(EXIT_INPUT, "--mask: expected three numbers FX,FY,FZ, got '%s'", v);
    } else {
      usage(stderr);
      die(EXIT_INPUT, "unknown option %s", a);
    }
  }
  if (!export_dir) { usage(stderr); die(EXIT_INPUT, "--export DIR is required"); }
  if (mjVERSION_HEADER != mj_version())
    die(1, "MuJoCo headers (%d) and library (%d) differ: rebuild (python -m mjx_guidedog.deploy build)", mjVERSION_HEADER, mj_version());

  static Export e;
  if (ptest) {
    if (!act_out) die(EXIT_INPUT, "--policy-test needs --actions-out");
    load_export(export_dir, &e, 0);
    int n = policy_test(&e, ptest, act_out);
    if (!quiet) printf("policy test: %d observations -> %s\n", n, act_out);
    cleanup(0);
    return 0;
  }
  load_export(export_dir, &e, 1);
  Clip clip;
  load_clip(e.motion_path, e.trunk_com, &clip);
  Spec spec;
  char scene[4096];
  snprintf(scene, sizeof scene, "%s", model ? model : e.scene);
  load_model(&e, scene, 1, &spec);
  Gait gait = {0};
  if (gait_path) {
    gait.mass = mass > 0 ? mass : e.gait_mass;
    gait.gain = gain >= 0 ? gain : e.gait_gain;
    for (int k = 0; k < 3; k++) gait.mask[k] = mask[0] >= 0 || mask[1] >= 0 || mask[2] >= 0 ? mask[k] : e.gait_mask[k];
    load_gait(gait_path, e.ctrl_dt, &gait);
  }
  if (steps < 0) steps = e.max_steps;

  double settle_diff = settle(&e, &spec);
  if (settle_diff > 1e-5)
    die(EXIT_INPUT, "the settled start pose differs from the export's by %.3g (scene or MuJoCo build differs from the "
        "one exported with)", settle_diff);

  Episode ep = {0};
  ep.e = &e;
  ep.s = &spec;
  ep.c = &clip;
  ep.ring_len = (int)ceil(e.latency / e.sim_dt) + 2;
  G.ring = xcalloc((size_t)ep.ring_len * NSENS, sizeof(double));
  ep.ring = G.ring;
  episode_reset(&ep, start_phase);

  FILE *fcsv = csv ? open_output(csv) : NULL, *fobs = obs_out ? open_output(obs_out) : NULL;
  FILE *fact = act_out ? open_output(act_out) : NULL;
  if (fcsv) {
    fputs("step,time,reward", fcsv);
    for (int i = 0; i < NTERMS; i++) fprintf(fcsv, ",r_%s", TERM_NAMES[i]);
    fputs(",x,y,z,forward_speed", fcsv);
    for (int j = 0; j < NJ; j++) {
      char nm[64];
      snprintf(nm, sizeof nm, "%s", e.joint_names[j]);
      char *suffix = strstr(nm, "_joint");
      if (suffix) *suffix = '\0';
      fprintf(fcsv, ",q_%s", nm);
    }
    for (int j = 0; j < NJ; j++) {
      char nm[64];
      snprintf(nm, sizeof nm, "%s", e.joint_names[j]);
      char *suffix = strstr(nm, "_joint");
      if (suffix) *suffix = '\0';
      fprintf(fcsv, ",tau_%s", nm);
    }
    fputs(",fx,fy,fz,done\n", fcsv);
  }
  double *obs = xcalloc((size_t)e.obs_dim, sizeof(double));
  double *ba = xcalloc((size_t)e.max_width, sizeof(double)), *bb = xcalloc((size_t)e.max_width, sizeof(double));
  G.obs_rows = obs; /* freed by cleanup on an error exit */
  observation(&ep, G.d->qpos, start_phase, obs);
  if (fobs) write_row(fobs, obs, e.obs_dim);
  double ret = 0, speed_sum = 0, x0 = G.d->qpos[0], y0 = G.d->qpos[1];
  int fell = 0, fail_step = 0;
  StepOut so;
  memset(&so, 0, sizeof so);
  long gait_offset = (long)nearbyint(gait_start / e.ctrl_dt);
  double t_start = now_s();
  long k;
  for (k = 0; k < steps; k++) {
    double a[NJ];
    policy_act(&e, obs, a, ba, bb);
    if (fact) write_row(fact, a, NJ);
    episode_step(&ep, a, gait_path ? &gait : NULL, (int)((gait_offset + k) % (gait_path ? gait.n : 1)), &so);
    ret += so.reward;
    speed_sum += so.forward_speed;
    double t = ep.t0 + ep.steps * e.ctrl_dt;
    observation(&ep, G.d->qpos, t, obs);
    if (fobs) write_row(fobs, obs, e.obs_dim);
    if (fcsv) {
      fprintf(fcsv, "%ld,%.6f,%.9g", k + 1, (k + 1) * e.ctrl_dt, so.reward);
      for (int i = 0; i < NTERMS; i++) fprintf(fcsv, ",%.9g", so.terms[i]);
      fprintf(fcsv, ",%.9g,%.9g,%.9g,%.9g", G.d->qpos[0], G.d->qpos[1], G.d->qpos[2], so.forward_speed);
      for (int j = 0; j < NJ; j++) fprintf(fcsv, ",%.9g", G.d->qpos[spec.qadr[j]]);
      for (int j = 0; j < NJ; j++) fprintf(fcsv, ",%.9g", so.torque[j]);
      fprintf(fcsv, ",%.9g,%.9g,%.9g,%d\n", so.handle_force[0], so.handle_force[1], so.handle_force[2],
              so.failed || k + 1 == steps);
    }
    if (so.failed) { fell = 1; fail_step = (int)(k + 1); k++; break; }
  }
  double wall = now_s() - t_start;
  long done_steps = k;
  double sim_time = done_steps * e.ctrl_dt;
  double dist = hypot(G.d->qpos[0] - x0, G.d->qpos[1] - y0);
  double mean_speed = done_steps ? speed_sum / done_steps : 0;
  double rtf = wall > 0 ? sim_time / wall : INFINITY;
  double phys_rate = wall > 0 ? done_steps * e.n_substeps / wall : INFINITY;
  free(obs); free(ba); free(bb);
  G.obs_rows = NULL;
  char causes[128] = "";
  for (int i = 0; i < NFAIL; i++)
    if (so.fail[i]) { if (causes[0]) strcat(causes, "+"); strcat(causes, FAIL_NAMES[i]); }
  commit_outputs();
  if (!quiet) {
    printf("export      %s (format %d, MuJoCo %s%s%s)\n", export_dir, FORMAT_VERSION, mj_versionString(),
           e.stage[0] ? ", stage " : "", e.stage);
    printf("episode     %ld of %ld steps (%.2f s), start phase %.3f s, gait %s", done_steps, steps, sim_time, start_phase,
           gait_path ? gait_path : "none");
    if (gait_path) printf(" (%.1f kg x gain %.3g)", gait.mass, gait.gain);
    printf("\nreturn      %.3f (%.3f per step)\n", ret, done_steps ? ret / done_steps : 0.0);
    if (fell) printf("fell        yes, at step %d (%s)\n", fail_step, causes);
    else printf("fell        no\n");
    printf("distance    %.3f m (trunk x-y displacement), mean forward speed %.3f m/s\n", dist, mean_speed);
    printf("speed       %.0f physics steps/s, %.0f control steps/s, real-time factor %.1fx (%.3f s wall)\n",
           phys_rate, done_steps / (wall > 0 ? wall : 1e-9), rtf, wall);
  }
  if (json)
    printf("{\"return\": %.9g, \"steps\": %ld, \"fell\": %s, \"fail_step\": %d, \"fail_causes\": \"%s\", "
           "\"distance\": %.9g, \"mean_forward_speed\": %.9g, \"wall_s\": %.9g, \"real_time_factor\": %.9g, "
           "\"physics_steps_per_s\": %.9g, \"settle_diff\": %.3g}\n",
           ret, done_steps, fell ? "true" : "false", fail_step, causes, dist, mean_speed, wall, rtf, phys_rate, settle_diff);
  cleanup(0);
  return 0;
}
