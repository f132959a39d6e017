/* ---- lapcam.fmus.cosimulation: FMI 3.0 co-simulation on SUNDIALS CVODE --------------------
 * Inserted into the generated wrapper after its evaluation functions. The co-simulation
 * instance is the model-exchange instance plus a CVODE integrator (BDF, Newton iteration, dense
 * direct linear solver) whose right-hand side is evaluate() and whose Jacobian is assembled
 * column by column from the generated forward directional derivatives (evaluate_forward()),
 * so the Newton matrix is the model's exact Jacobian, not a finite-difference one.
 * Inputs are held constant over a communication step (zero-order hold, as an importer without
 * input derivatives sets them). The integrator keeps its history from one step to the next and
 * restarts (CVodeReInit) only when an input, a parameter, a state or the time was changed by
 * the importer since the last step: a jump of an input is a discontinuity of the right-hand
 * side, across which BDF history would be wrong.
 */
#if N_ZERO > 0
#error "lapcam co-simulation: models with event indicators are not supported"
#endif
#include <cvode/cvode.h>
#include <nvector/nvector_serial.h>
#include <sunlinsol/sunlinsol_dense.h>
#include <sunmatrix/sunmatrix_dense.h>
#if SUNDIALS_VERSION_MAJOR != 6
#error "lapcam co-simulation: written for SUNDIALS 6 (CVodeSetErrHandlerFn is gone in 7)"
#endif

#define LAPCAM_N_KNOWN (N_X + N_U + N_P)
typedef struct {
  SUNContext context;
  void* cvode;
  N_Vector y;
  N_Vector atol;
  SUNMatrix jacobian;
  SUNLinearSolver solver;
  double rtol;
  /* states, inputs and parameters and time after the last step: a change means restart */
  double known[LAPCAM_N_KNOWN + 1];
  int started;
} lapcam_cs_state;

static void lapcam_cs_free(casadi_fmi_memory* m) {
  lapcam_cs_state* s;
  if (!m || !m->cs) return;
  s = (lapcam_cs_state*)m->cs;
  if (s->cvode) CVodeFree(&s->cvode);
  if (s->solver) SUNLinSolFree(s->solver);
  if (s->jacobian) SUNMatDestroy(s->jacobian);
  if (s->y) N_VDestroy(s->y);
  if (s->atol) N_VDestroy(s->atol);
  if (s->context) SUNContext_Free(&s->context);
  free(s);
  m->cs = 0;
}

static void lapcam_cs_tolerance(casadi_fmi_memory* m, fmi3Boolean defined, fmi3Float64 tolerance) {
  lapcam_cs_state* s = (lapcam_cs_state*)m->cs;
  /* The importer's tolerance (1e-6, the co-simulation master's default, when it gives none)
   * is asked of the results; BDF controls the local error, and on the stiff tissue bed the
   * global error grew to 50 x rtol (Plant, gap step: 1.0e-4 N at rtol 1e-6, 7e-9 N at 1e-8,
   * against the master on model exchange at 1e-9), so CVODE runs ten times tighter. */
  if (s) s->rtol = 0.1 * (defined && tolerance > 0 ? tolerance : 1e-6);
}

static int lapcam_cs_rhs(sunrealtype t, N_Vector y, N_Vector ydot, void* user_data) {
  casadi_fmi_memory* m = (casadi_fmi_memory*)user_data;
  const double* x = N_VGetArrayPointer(y);
  double* dx = N_VGetArrayPointer(ydot);
  size_t i;
  m->t = t;
  for (i = 0; i < N_X; ++i) m->v[x_vr[i]] = x[i];
  m->up_to_date = 0;
  /* a failed or non-finite evaluation is recoverable: CVODE retries with a smaller step */
  if (evaluate(m)) return 1;
  m->up_to_date = 1;
  for (i = 0; i < N_X; ++i) dx[i] = m->xdot[i];
  return 0;
}

static int lapcam_cs_jacobian(sunrealtype t, N_Vector y, N_Vector fy, SUNMatrix J,
                              void* user_data, N_Vector tmp1, N_Vector tmp2, N_Vector tmp3) {
  casadi_fmi_memory* m = (casadi_fmi_memory*)user_data;
  const double* x = N_VGetArrayPointer(y);
  size_t i, j, k, p;
  int c, flag = 0;
  double* column;
  (void)fy; (void)tmp1; (void)tmp2; (void)tmp3;
  m->t = t;
  for (i = 0; i < N_X; ++i) m->v[x_vr[i]] = x[i];
  m->up_to_date = 0;
  if (evaluate(m)) return 1;
  m->up_to_date = 1;
  /* One forward directional derivative per colour: the columns of a colour share no row of
   * the sparsity pattern (ModelStructure), so seeding them together gives each of their
   * entries exactly (lapcam_cs_colours, written by lapcam.fmus.cosimulation). */
  memset(m->d, 0, sizeof(m->d));
  for (c = 0; c < LAPCAM_N_COLOURS && !flag; ++c) {
    for (k = lapcam_colour_start[c]; k < lapcam_colour_start[c + 1]; ++k)
      m->d[x_vr[lapcam_colour_column[k]]] = 1.0;
    flag = evaluate_forward(m);
    for (k = lapcam_colour_start[c]; k < lapcam_colour_start[c + 1]; ++k) {
      j = lapcam_colour_column[k];
      column = SM_COLUMN_D(J, j);
      for (i = 0; i < N_X; ++i) column[i] = 0.0;
      for (p = lapcam_pattern_start[j]; p < lapcam_pattern_start[j + 1]; ++p)
        column[lapcam_pattern_row[p]] = m->d[xdot_vr[lapcam_pattern_row[p]]];
    }
    memset(m->d, 0, sizeof(m->d));
  }
  /* Rows that depend on (nearly) every state - the contact forces summed over the whole tissue
   * bed - would join every column into one colour: one adjoint derivative each instead. */
  for (k = 0; k < LAPCAM_N_DENSE && !flag; ++k) {
    i = lapcam_dense_row[k];
    m->d[xdot_vr[i]] = 1.0;
    flag = evaluate_adjoint(m);
    for (j = 0; j < N_X; ++j) SM_ELEMENT_D(J, i, j) = m->d[x_vr[j]];
    memset(m->d, 0, sizeof(m->d));
  }
  return flag ? 1 : 0;
}

static void lapcam_cs_error(int code, const char* module, const char* function, char* message,
                            void* user_data) {
  casadi_fmi_memory* m = (casadi_fmi_memory*)user_data;
  lapcam_log(m, code < 0 ? fmi3Error : fmi3Warning,
             code < 0 ? "logStatusError" : "logStatusWarning",
             "%s %s (flag %d): %s", module, function, code, message);
}

static void lapcam_cs_knowns(const casadi_fmi_memory* m, double* out) {
  size_t i, k = 0;
  for (i = 0; i < N_X; ++i) out[k++] = m->v[x_vr[i]];
  for (i = 0; i < N_U; ++i) out[k++] = m->v[u_vr[i]];
  for (i = 0; i < N_P; ++i) out[k++] = m->v[p_vr[i]];
  out[k] = m->t;
}

/* Whether the importer changed a state, input or parameter (or the time) since the last step
 * enough to restart the integrator. States, parameters and time: any change beyond rounding
 * (an importer that interpolates a constant input, FMPy, sets it a few units in the last
 * place apart from step to step). Inputs: a change of more than 1e-3 of the input's nominal
 * value is a jump (a step of the stator gap); smaller changes - an input coupled to another
 * FMU's output, which moves a little at every communication point of a fine grid - keep the
 * BDF history and step size, and CVODE's error test absorbs the small kink of the right-hand
 * side. A restart at every such point would cost a Jacobian (N_X directional derivatives)
 * and order-1 steps per communication step. */
static int lapcam_cs_changed(const double* now, const double* before) {
  size_t k;
  double tolerance;
  for (k = 0; k <= LAPCAM_N_KNOWN; ++k) {
    tolerance = 1e-12 * (fabs(now[k]) + fabs(before[k]));
    if (k >= N_X && k < N_X + N_U) tolerance = 1e-3 * lapcam_u_nominal[k - N_X];
    if (k == LAPCAM_N_KNOWN) tolerance += 1e-12;
    if (fabs(now[k] - before[k]) > tolerance) return 1;
  }
  return 0;
}

/* CVODE created on the first step, (re)started when the importer changed anything */
static int lapcam_cs_start(casadi_fmi_memory* m, lapcam_cs_state* s) {
  double now[LAPCAM_N_KNOWN + 1];
  double* y;
  size_t i;
  int flag = 0;
  lapcam_cs_knowns(m, now);
  if (s->started && !lapcam_cs_changed(now, s->known)) return 0;
  y = N_VGetArrayPointer(s->y);
  for (i = 0; i < N_X; ++i) y[i] = m->v[x_vr[i]];
  if (!s->cvode) {
    double* atol = N_VGetArrayPointer(s->atol);
    /* absolute tolerance rtol x nominal per state, as the co-simulation master uses */
    for (i = 0; i < N_X; ++i) atol[i] = s->rtol * lapcam_x_nominal[i];
    s->cvode = CVodeCreate(CV_BDF, s->context);
    if (!s->cvode) return -1;
    flag = CVodeSetErrHandlerFn(s->cvode, lapcam_cs_error, m);
    if (!flag) flag = CVodeInit(s->cvode, lapcam_cs_rhs, m->t, s->y);
    if (!flag) flag = CVodeSVtolerances(s->cvode, s->rtol, s->atol);
    if (!flag) flag = CVodeSetUserData(s->cvode, m);
    if (!flag) flag = CVodeSetLinearSolver(s->cvode, s->solver, s->jacobian);
    if (!flag) flag = CVodeSetJacFn(s->cvode, lapcam_cs_jacobian);
    if (!flag) flag = CVodeSetMaxNumSteps(s->cvode, 100000);
  } else {
    flag = CVodeReInit(s->cvode, m->t, s->y);
  }
  s->started = !flag;
  return flag;
}

static fmi3Status lapcam_cs_do_step(casadi_fmi_memory* m, double t0, double h,
                                    fmi3Float64* last) {
  lapcam_cs_state* s = (lapcam_cs_state*)m->cs;
  double t_end = t0 + h, t_reached = t0;
  const double* y;
  size_t i;
  int flag;
  *last = m->t;
  if (!s) {
    lapcam_log(m, fmi3Error, "logStatusError",
               "fmi3DoStep: this instance was not instantiated for co-simulation");
    return fmi3Error;
  }
  if (!(h > 0) || fabs(t0 - m->t) > 1e-9 * (1.0 + fabs(t0))) {
    lapcam_log(m, fmi3Error, "logStatusError",
               "fmi3DoStep: communication point %.17g with step %.17g; the FMU is at t = %.17g",
               t0, h, m->t);
    return fmi3Error;
  }
  m->t = t0;
  if (N_X > 0) {
    if (lapcam_cs_start(m, s)) {
      lapcam_log(m, fmi3Error, "logStatusError", "fmi3DoStep: CVODE setup failed at t = %.17g", t0);
      return fmi3Error;
    }
    flag = CVodeSetStopTime(s->cvode, t_end);
    if (flag == CV_SUCCESS) flag = CVode(s->cvode, t_end, s->y, &t_reached, CV_NORMAL);
    y = N_VGetArrayPointer(s->y);
    for (i = 0; i < N_X; ++i) m->v[x_vr[i]] = y[i];
    m->t = flag < 0 ? t_reached : t_end;
    m->up_to_date = 0;
    if (flag < 0) {
      *last = t_reached;
      lapcam_log(m, fmi3Error, "logStatusError",
                 "fmi3DoStep: CVODE failed (flag %d) at t = %.17g in the step [%.17g, %.17g]",
                 flag, t_reached, t0, t_end);
      return fmi3Error;
    }
  } else {
    m->t = t_end;
    m->up_to_date = 0;
  }
  lapcam_cs_knowns(m, s->known);
  *last = m->t;
  return fmi3OK;
}

FMI3_Export fmi3Instance fmi3InstantiateCoSimulation(fmi3String instanceName,
    fmi3String instantiationToken,
    fmi3String resourcePath,
    fmi3Boolean visible,
    fmi3Boolean loggingOn,
    fmi3Boolean eventModeUsed,
    fmi3Boolean earlyReturnAllowed,
    const fmi3ValueReference requiredIntermediateVariables[],
    size_t nRequiredIntermediateVariables,
    fmi3InstanceEnvironment instanceEnvironment,
    fmi3LogMessageCallback logMessage,
    fmi3IntermediateUpdateCallback intermediateUpdate) {
  casadi_fmi_memory* m;
  lapcam_cs_state* s;
  (void)eventModeUsed; (void)earlyReturnAllowed; (void)requiredIntermediateVariables;
  (void)nRequiredIntermediateVariables; (void)intermediateUpdate;
  if (!instantiationToken || strcmp(instantiationToken, lapcam_token) != 0) {
    if (logMessage) logMessage(instanceEnvironment, fmi3Error, "logStatusError",
        "fmi3InstantiateCoSimulation: wrong instantiationToken (not this FMU's)");
    return 0;
  }
  m = (casadi_fmi_memory*)fmi3InstantiateModelExchange(instanceName, instantiationToken,
      resourcePath, visible, loggingOn, instanceEnvironment, logMessage);
  if (!m) return 0;
  s = (lapcam_cs_state*)calloc(1, sizeof(lapcam_cs_state));
  m->cs = s;
  if (!s || SUNContext_Create(NULL, &s->context)) {
    lapcam_log(m, fmi3Error, "logStatusError", "fmi3InstantiateCoSimulation: out of memory");
    fmi3FreeInstance(m);
    return 0;
  }
  s->rtol = 1e-6;
  /* at least one element: SUNDIALS refuses empty vectors, and a state-less model skips CVODE */
  s->y = N_VNew_Serial(N_X > 0 ? N_X : 1, s->context);
  s->atol = N_VNew_Serial(N_X > 0 ? N_X : 1, s->context);
  s->jacobian = SUNDenseMatrix(N_X > 0 ? N_X : 1, N_X > 0 ? N_X : 1, s->context);
  s->solver = s->y && s->jacobian ? SUNLinSol_Dense(s->y, s->jacobian, s->context) : 0;
  if (!s->y || !s->atol || !s->jacobian || !s->solver) {
    lapcam_log(m, fmi3Error, "logStatusError", "fmi3InstantiateCoSimulation: SUNDIALS setup failed");
    fmi3FreeInstance(m);
    return 0;
  }
  return m;
}

FMI3_Export fmi3Status fmi3EnterStepMode(fmi3Instance instance) {
  (void)instance;
  return fmi3OK;
}

FMI3_Export fmi3Status fmi3DoStep(fmi3Instance instance,
    fmi3Float64 currentCommunicationPoint,
    fmi3Float64 communicationStepSize,
    fmi3Boolean noSetFMUStatePriorToCurrentPoint,
    fmi3Boolean* eventHandlingNeeded,
    fmi3Boolean* terminateSimulation,
    fmi3Boolean* earlyReturn,
    fmi3Float64* lastSuccessfulTime) {
  fmi3Float64 last;
  fmi3Status status;
  (void)noSetFMUStatePriorToCurrentPoint;
  status = lapcam_cs_do_step((casadi_fmi_memory*)instance, currentCommunicationPoint,
                             communicationStepSize, &last);
  if (eventHandlingNeeded) *eventHandlingNeeded = fmi3False;
  if (terminateSimulation) *terminateSimulation = fmi3False;
  if (earlyReturn) *earlyReturn = fmi3False;
  if (lastSuccessfulTime) *lastSuccessfulTime = last;
  return status;
}
/* ------------------------------------------------------------------------------------------ */
