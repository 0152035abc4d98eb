/*
 * FMI 2.0 Co-Simulation wrapper for the CasADi-generated vehicle single-track model.
 *
 * Built by plant/fmu_build.py together with two generated files:
 *   vehicle_model_gen.c/.h  CasADi C code of vehicle_step, vehicle_substep, vehicle_outputs and
 *                           vehicle_initial_state (plant/vehicle_model.py)
 *   vehicle_layout.h        the variable table: counts, value-reference offsets, names, start
 *                           values and parameter checks (same table as modelDescription.xml)
 *
 * Value references are indices into one array of reals, in this order:
 *   [initial conditions | vehicle parameters | inputs | outputs]
 * Parameters are variability="fixed": settable until fmi2ExitInitializationMode. Inputs are held
 * constant over a communication step. Outputs are functions of the state only (no direct
 * feedthrough) and are refreshed after initialisation and after every fmi2DoStep.
 *
 * Every FMI 2.0 function is exported (masters look them all up); Model Exchange functions and the
 * directional derivative return fmi2Error, as this FMU implements Co-Simulation only.
 */

#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <string.h>

#include "fmi2Functions.h"
#include "vehicle_layout.h"
#include "vehicle_model_gen.h"

#define MAX2(a, b) ((a) > (b) ? (a) : (b))
#define MAX4(a, b, c, d) MAX2(MAX2(a, b), MAX2(c, d))
#define SZ_ARG MAX4(vehicle_step_SZ_ARG, vehicle_substep_SZ_ARG, vehicle_outputs_SZ_ARG, vehicle_initial_state_SZ_ARG)
#define SZ_RES MAX4(vehicle_step_SZ_RES, vehicle_substep_SZ_RES, vehicle_outputs_SZ_RES, vehicle_initial_state_SZ_RES)
#define SZ_IW  MAX4(vehicle_step_SZ_IW, vehicle_substep_SZ_IW, vehicle_outputs_SZ_IW, vehicle_initial_state_SZ_IW)
#define SZ_W   MAX4(vehicle_step_SZ_W, vehicle_substep_SZ_W, vehicle_outputs_SZ_W, vehicle_initial_state_SZ_W)

#define STATE_MAGIC 0x56535431u /* "VST1" */

typedef enum {
    MODE_INSTANTIATED = 0,
    MODE_INITIALIZATION = 1,
    MODE_STEP = 2,
    MODE_TERMINATED = 3,
    MODE_ERROR = 4
} Mode;

/* Everything that defines the simulation state (what fmi2GetFMUstate saves). */
typedef struct {
    unsigned int magic;
    int mode;
    double time;
    double start_time;
    double v[VST_NVR];
    double x[VST_NX];
} SimState;

typedef struct {
    fmi2CallbackLogger logger;
    fmi2CallbackAllocateMemory allocate;
    fmi2CallbackFreeMemory free_memory;
    fmi2ComponentEnvironment env;
    char *instance_name;
    fmi2Boolean logging_on;
    SimState s;
    /* CasADi work arrays (one set per instance, so instances are independent) */
    const casadi_real *arg[SZ_ARG + 1];
    casadi_real *res[SZ_RES + 1];
    casadi_int iw[SZ_IW + 1];
    casadi_real w[SZ_W + 1];
} Instance;

/* ---------------------------------------------------------------------------------------------- */

static void log_msg(Instance *inst, fmi2Status status, const char *category, const char *fmt, ...) {
    char buf[512];
    va_list ap;
    if (!inst || !inst->logger) return;
    if (!inst->logging_on && status < fmi2Warning) return;
    va_start(ap, fmt);
    vsnprintf(buf, sizeof buf, fmt, ap);
    va_end(ap);
    inst->logger(inst->env, inst->instance_name, status, category, "%s", buf);
}

#define LOG_ERROR(inst, ...) log_msg((inst), fmi2Error, "logStatusError", __VA_ARGS__)
#define LOG_CALL(inst, ...) log_msg((inst), fmi2OK, "logCalls", __VA_ARGS__)

static fmi2Status fail(Instance *inst, const char *fmt_fn, const char *why) {
    LOG_ERROR(inst, "%s: %s", fmt_fn, why);
    return fmi2Error;
}

/* Modes in which a function may be called; on a violation log and return fmi2Error. */
#define M(m) (1u << (m))
static int mode_ok(Instance *inst, const char *fn, unsigned int allowed) {
    if (!inst) return 0;
    if (!(allowed & M(inst->s.mode))) {
        static const char *const names[] = {"instantiated", "initialization", "step", "terminated", "error"};
        LOG_ERROR(inst, "%s: not allowed in %s mode", fn, names[inst->s.mode]);
        return 0;
    }
    return 1;
}

static const double *params(const Instance *inst) { return &inst->s.v[VST_VR_P]; }

static int eval_initial_state(Instance *inst) {
    inst->arg[0] = &inst->s.v[VST_VR_Q];
    inst->arg[1] = params(inst);
    inst->res[0] = inst->s.x;
    return vehicle_initial_state(inst->arg, inst->res, inst->iw, inst->w, 0);
}

static int eval_outputs(Instance *inst) {
    inst->arg[0] = inst->s.x;
    inst->arg[1] = &inst->s.v[VST_VR_U];
    inst->arg[2] = params(inst);
    inst->res[0] = &inst->s.v[VST_VR_Y];
    return vehicle_outputs(inst->arg, inst->res, inst->iw, inst->w, 0);
}

static int all_finite(const double *a, int n) {
    int i;
    for (i = 0; i < n; i++) if (!isfinite(a[i])) return 0;
    return 1;
}

/* The same checks as VehicleParams.__post_init__ (values come from vehicle_layout.h). */
static int check_parameters(Instance *inst) {
    int i;
    for (i = 0; i < VST_NQ + VST_NP; i++) {
        const double value = inst->s.v[VST_VR_Q + i];
        const int check = VST_CHECK[i];
        const char *problem = NULL;
        if (!isfinite(value)) problem = "must be finite";
        else if (check == VST_CHECK_POSITIVE && !(value > 0.0)) problem = "must be > 0";
        else if (check == VST_CHECK_NON_NEGATIVE && !(value >= 0.0)) problem = "must be >= 0";
        else if (check == VST_CHECK_FRACTION && !(value >= 0.0 && value <= 1.0)) problem = "must be in [0, 1]";
        else if (check == VST_CHECK_MODEL_CHOICE && !(value == 0.0 || value == 1.0)) problem = "must be 0 or 1";
        if (problem) {
            LOG_ERROR(inst, "parameter %s = %g %s", VST_NAMES[VST_VR_Q + i], value, problem);
            return 0;
        }
    }
    return 1;
}

static void set_defaults(Instance *inst) {
    memset(&inst->s, 0, sizeof inst->s);
    inst->s.magic = STATE_MAGIC;
    inst->s.mode = MODE_INSTANTIATED;
    memcpy(inst->s.v, VST_START, sizeof inst->s.v);
}

/* In instantiated/initialization mode the outputs show the initial state of the current values. */
static void refresh_initial_outputs(Instance *inst) {
    if (all_finite(&inst->s.v[VST_VR_Q], VST_NQ + VST_NP) && inst->s.v[VST_VR_P + VST_P_WHEEL_RADIUS] > 0.0) {
        eval_initial_state(inst);
        eval_outputs(inst);
    }
}

/* ---------------------------------------------------------------------------------------------- */
/* Common functions                                                                               */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }

const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
    Instance *inst = (Instance *)c;
    size_t i;
    int j, known;
    if (!inst) return fmi2Error;
    for (i = 0; i < nCategories; i++) {
        known = 0;
        for (j = 0; j < VST_N_LOG_CATEGORIES; j++)
            if (categories[i] && strcmp(categories[i], VST_LOG_CATEGORIES[j]) == 0) known = 1;
        if (!known) return fail(inst, "fmi2SetDebugLogging", "unknown log category");
    }
    inst->logging_on = loggingOn;
    return fmi2OK;
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn) {
    Instance *inst;
    size_t len;
    (void)fmuResourceLocation;
    (void)visible;
    if (!functions || !functions->allocateMemory || !functions->freeMemory) return NULL;
    if (!instanceName || !instanceName[0]) {
        if (functions->logger)
            functions->logger(functions->componentEnvironment, "?", fmi2Error, "logStatusError",
                              "fmi2Instantiate: missing instance name");
        return NULL;
    }
    if (fmuType != fmi2CoSimulation) {
        if (functions->logger)
            functions->logger(functions->componentEnvironment, instanceName, fmi2Error, "logStatusError",
                              "fmi2Instantiate: " VST_MODEL_IDENTIFIER " supports Co-Simulation only");
        return NULL;
    }
    if (!fmuGUID || strcmp(fmuGUID, VST_GUID) != 0) {
        if (functions->logger)
            functions->logger(functions->componentEnvironment, instanceName, fmi2Error, "logStatusError",
                              "fmi2Instantiate: GUID %s does not match " VST_GUID, fmuGUID ? fmuGUID : "(null)");
        return NULL;
    }
    inst = (Instance *)functions->allocateMemory(1, sizeof(Instance));
    if (!inst) return NULL;
    len = strlen(instanceName) + 1;
    inst->instance_name = (char *)functions->allocateMemory(len, 1);
    if (!inst->instance_name) {
        functions->freeMemory(inst);
        return NULL;
    }
    memcpy(inst->instance_name, instanceName, len);
    inst->logger = functions->logger;
    inst->allocate = functions->allocateMemory;
    inst->free_memory = functions->freeMemory;
    inst->env = functions->componentEnvironment;
    inst->logging_on = loggingOn;
    set_defaults(inst);
    refresh_initial_outputs(inst);
    LOG_CALL(inst, "fmi2Instantiate: %s", VST_MODEL_IDENTIFIER);
    return inst;
}

void fmi2FreeInstance(fmi2Component c) {
    Instance *inst = (Instance *)c;
    fmi2CallbackFreeMemory free_memory;
    if (!inst) return;
    free_memory = inst->free_memory;
    free_memory(inst->instance_name);
    free_memory(inst);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    Instance *inst = (Instance *)c;
    (void)toleranceDefined;
    (void)tolerance; /* fixed-step integrator: the tolerance is not used */
    (void)stopTimeDefined;
    (void)stopTime;
    if (!mode_ok(inst, "fmi2SetupExperiment", M(MODE_INSTANTIATED))) return fmi2Error;
    if (!isfinite(startTime)) return fail(inst, "fmi2SetupExperiment", "startTime must be finite");
    inst->s.start_time = startTime;
    inst->s.time = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    Instance *inst = (Instance *)c;
    if (!mode_ok(inst, "fmi2EnterInitializationMode", M(MODE_INSTANTIATED))) return fmi2Error;
    inst->s.mode = MODE_INITIALIZATION;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    Instance *inst = (Instance *)c;
    if (!mode_ok(inst, "fmi2ExitInitializationMode", M(MODE_INITIALIZATION))) return fmi2Error;
    if (!check_parameters(inst)) {
        inst->s.mode = MODE_ERROR;
        return fmi2Error;
    }
    if (eval_initial_state(inst) || eval_outputs(inst) || !all_finite(inst->s.x, VST_NX)) {
        inst->s.mode = MODE_ERROR;
        return fail(inst, "fmi2ExitInitializationMode", "initial state could not be computed");
    }
    inst->s.time = inst->s.start_time;
    inst->s.mode = MODE_STEP;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c) {
    Instance *inst = (Instance *)c;
    if (!mode_ok(inst, "fmi2Terminate", M(MODE_STEP) | M(MODE_ERROR))) return fmi2Error;
    inst->s.mode = MODE_TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c) {
    Instance *inst = (Instance *)c;
    if (!inst) return fmi2Error;
    set_defaults(inst);
    refresh_initial_outputs(inst);
    return fmi2OK;
}

/* ---------------------------------------------------------------------------------------------- */
/* Getting and setting variable values                                                            */

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
    Instance *inst = (Instance *)c;
    size_t i;
    if (!mode_ok(inst, "fmi2GetReal", M(MODE_INSTANTIATED) | M(MODE_INITIALIZATION) | M(MODE_STEP) |
                                          M(MODE_TERMINATED) | M(MODE_ERROR)))
        return fmi2Error;
    if (nvr > 0 && (!vr || !value)) return fail(inst, "fmi2GetReal", "null argument");
    for (i = 0; i < nvr; i++)
        if (vr[i] >= VST_NVR) {
            LOG_ERROR(inst, "fmi2GetReal: unknown value reference %u", vr[i]);
            return fmi2Error;
        }
    for (i = 0; i < nvr; i++) value[i] = inst->s.v[vr[i]];
    return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[]) {
    Instance *inst = (Instance *)c;
    size_t i;
    int before_init;
    if (!mode_ok(inst, "fmi2SetReal", M(MODE_INSTANTIATED) | M(MODE_INITIALIZATION) | M(MODE_STEP)))
        return fmi2Error;
    if (nvr > 0 && (!vr || !value)) return fail(inst, "fmi2SetReal", "null argument");
    before_init = inst->s.mode != MODE_STEP;
    /* check everything first, so a rejected call changes nothing */
    for (i = 0; i < nvr; i++) {
        const fmi2ValueReference r = vr[i];
        if (r >= VST_NVR) {
            LOG_ERROR(inst, "fmi2SetReal: unknown value reference %u", r);
            return fmi2Error;
        }
        if (r >= VST_VR_Y) {
            LOG_ERROR(inst, "fmi2SetReal: %s is an output", VST_NAMES[r]);
            return fmi2Error;
        }
        if (r < VST_VR_U && !before_init) {
            LOG_ERROR(inst, "fmi2SetReal: parameter %s is fixed after initialisation", VST_NAMES[r]);
            return fmi2Error;
        }
        if (!isfinite(value[i])) {
            LOG_ERROR(inst, "fmi2SetReal: %s = %g is not finite", VST_NAMES[r], value[i]);
            return fmi2Error;
        }
    }
    for (i = 0; i < nvr; i++) inst->s.v[vr[i]] = value[i];
    if (before_init) refresh_initial_outputs(inst);
    return fmi2OK;
}

/* There are no Integer, Boolean or String variables: only empty requests succeed. */
static fmi2Status no_variables(fmi2Component c, const char *fn, size_t nvr) {
    Instance *inst = (Instance *)c;
    if (!inst) return fmi2Error;
    if (nvr == 0) return fmi2OK;
    return fail(inst, fn, "this FMU has no variables of this type");
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[]) {
    (void)vr; (void)value;
    return no_variables(c, "fmi2GetInteger", nvr);
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[]) {
    (void)vr; (void)value;
    return no_variables(c, "fmi2GetBoolean", nvr);
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]) {
    (void)vr; (void)value;
    return no_variables(c, "fmi2GetString", nvr);
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[]) {
    (void)vr; (void)value;
    return no_variables(c, "fmi2SetInteger", nvr);
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[]) {
    (void)vr; (void)value;
    return no_variables(c, "fmi2SetBoolean", nvr);
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[]) {
    (void)vr; (void)value;
    return no_variables(c, "fmi2SetString", nvr);
}

/* ---------------------------------------------------------------------------------------------- */
/* FMU state: the whole simulation state is one flat struct                                       */

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    Instance *inst = (Instance *)c;
    SimState *copy;
    if (!inst) return fmi2Error;
    if (!FMUstate) return fail(inst, "fmi2GetFMUstate", "null argument");
    copy = (SimState *)*FMUstate;
    if (!copy) {
        copy = (SimState *)inst->allocate(1, sizeof(SimState));
        if (!copy) return fail(inst, "fmi2GetFMUstate", "out of memory");
    }
    *copy = inst->s;
    *FMUstate = copy;
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    Instance *inst = (Instance *)c;
    const SimState *saved = (const SimState *)FMUstate;
    if (!inst) return fmi2Error;
    if (!saved || saved->magic != STATE_MAGIC) return fail(inst, "fmi2SetFMUstate", "invalid FMU state");
    inst->s = *saved;
    return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    Instance *inst = (Instance *)c;
    if (!inst) return fmi2Error;
    if (FMUstate && *FMUstate) {
        inst->free_memory(*FMUstate);
        *FMUstate = NULL;
    }
    return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    Instance *inst = (Instance *)c;
    (void)FMUstate;
    if (!inst) return fmi2Error;
    if (!size) return fail(inst, "fmi2SerializedFMUstateSize", "null argument");
    *size = sizeof(SimState);
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[], size_t size) {
    Instance *inst = (Instance *)c;
    const SimState *saved = (const SimState *)FMUstate;
    if (!inst) return fmi2Error;
    if (!saved || saved->magic != STATE_MAGIC) return fail(inst, "fmi2SerializeFMUstate", "invalid FMU state");
    if (!serializedState || size < sizeof(SimState)) return fail(inst, "fmi2SerializeFMUstate", "buffer too small");
    memcpy(serializedState, saved, sizeof(SimState));
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size,
                                   fmi2FMUstate *FMUstate) {
    Instance *inst = (Instance *)c;
    SimState tmp;
    if (!inst) return fmi2Error;
    if (!serializedState || !FMUstate || size != sizeof(SimState))
        return fail(inst, "fmi2DeSerializeFMUstate", "serialized state has the wrong size");
    memcpy(&tmp, serializedState, sizeof tmp);
    if (tmp.magic != STATE_MAGIC || tmp.mode < MODE_INSTANTIATED || tmp.mode > MODE_ERROR)
        return fail(inst, "fmi2DeSerializeFMUstate", "not a serialized " VST_MODEL_IDENTIFIER " state");
    if (!*FMUstate) {
        *FMUstate = inst->allocate(1, sizeof(SimState));
        if (!*FMUstate) return fail(inst, "fmi2DeSerializeFMUstate", "out of memory");
    }
    memcpy(*FMUstate, &tmp, sizeof tmp);
    return fmi2OK;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                        const fmi2Real dvKnown[], fmi2Real dvUnknown[]) {
    (void)vUnknown_ref; (void)nUnknown; (void)vKnown_ref; (void)nKnown; (void)dvKnown; (void)dvUnknown;
    return fail((Instance *)c, "fmi2GetDirectionalDerivative", "not provided (providesDirectionalDerivative=false)");
}

/* ---------------------------------------------------------------------------------------------- */
/* Model Exchange functions: not supported                                                        */

#define NOT_ME(fn) fail((Instance *)c, fn, "this is a Co-Simulation-only FMU")

fmi2Status fmi2EnterEventMode(fmi2Component c) { return NOT_ME("fmi2EnterEventMode"); }

fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *fmi2eventInfo) {
    (void)fmi2eventInfo;
    return NOT_ME("fmi2NewDiscreteStates");
}

fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) { return NOT_ME("fmi2EnterContinuousTimeMode"); }

fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi2Boolean *enterEventMode, fmi2Boolean *terminateSimulation) {
    (void)noSetFMUStatePriorToCurrentPoint; (void)enterEventMode; (void)terminateSimulation;
    return NOT_ME("fmi2CompletedIntegratorStep");
}

fmi2Status fmi2SetTime(fmi2Component c, fmi2Real time) {
    (void)time;
    return NOT_ME("fmi2SetTime");
}

fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t nx) {
    (void)x; (void)nx;
    return NOT_ME("fmi2SetContinuousStates");
}

fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real derivatives[], size_t nx) {
    (void)derivatives; (void)nx;
    return NOT_ME("fmi2GetDerivatives");
}

fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real eventIndicators[], size_t ni) {
    (void)eventIndicators; (void)ni;
    return NOT_ME("fmi2GetEventIndicators");
}

fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t nx) {
    (void)x; (void)nx;
    return NOT_ME("fmi2GetContinuousStates");
}

fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x_nominal[], size_t nx) {
    (void)x_nominal; (void)nx;
    return NOT_ME("fmi2GetNominalsOfContinuousStates");
}

/* ---------------------------------------------------------------------------------------------- */
/* Co-Simulation                                                                                  */

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    (void)vr; (void)nvr; (void)order; (void)value;
    return fail((Instance *)c, "fmi2SetRealInputDerivatives", "inputs are held constant (canInterpolateInputs=false)");
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[]) {
    (void)vr; (void)nvr; (void)order; (void)value;
    return fail((Instance *)c, "fmi2GetRealOutputDerivatives", "not provided (maxOutputDerivativeOrder=0)");
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    Instance *inst = (Instance *)c;
    const double h = communicationStepSize;
    double ratio, sub_h, n_nominal;
    long n, k;
    int err = 0;
    (void)noSetFMUStatePriorToCurrentPoint;
    if (!mode_ok(inst, "fmi2DoStep", M(MODE_STEP))) return fmi2Error;
    if (!isfinite(h) || !(h > 0.0)) {
        LOG_ERROR(inst, "fmi2DoStep: communicationStepSize %g must be > 0", h);
        return fmi2Error;
    }
    if (!isfinite(currentCommunicationPoint)) return fail(inst, "fmi2DoStep", "currentCommunicationPoint is not finite");
    inst->arg[1] = &inst->s.v[VST_VR_U];
    inst->arg[2] = params(inst);
    ratio = h / VST_DT_NOMINAL;
    n_nominal = floor(ratio + 0.5);
    if (n_nominal >= 1.0 && fabs(ratio - n_nominal) <= 1e-9 * n_nominal) {
        /* whole multiples of the nominal 10 ms step use the generated step function */
        n = (long)n_nominal;
        for (k = 0; k < n && !err; k++) {
            inst->arg[0] = inst->s.x;
            inst->res[0] = inst->s.x;
            err = vehicle_step(inst->arg, inst->res, inst->iw, inst->w, 0);
        }
    } else {
        /* any other step: equal sub-steps no longer than the nominal sub-step */
        n = (long)ceil(h / VST_H_MAX - 1e-9);
        if (n < 1) n = 1;
        sub_h = h / (double)n;
        inst->arg[3] = &sub_h;
        for (k = 0; k < n && !err; k++) {
            inst->arg[0] = inst->s.x;
            inst->res[0] = inst->s.x;
            err = vehicle_substep(inst->arg, inst->res, inst->iw, inst->w, 0);
        }
    }
    if (err || !all_finite(inst->s.x, VST_NX)) {
        inst->s.mode = MODE_ERROR;
        LOG_ERROR(inst, "fmi2DoStep: the state became non-finite at t = %g", currentCommunicationPoint);
        return fmi2Error;
    }
    eval_outputs(inst);
    inst->s.time = currentCommunicationPoint + h;
    return fmi2OK;
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    return fail((Instance *)c, "fmi2CancelStep", "fmi2DoStep never returns fmi2Pending");
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    Instance *inst = (Instance *)c;
    if (!inst || !value) return fmi2Error;
    if (s == fmi2DoStepStatus) {
        *value = inst->s.mode == MODE_ERROR ? fmi2Error : fmi2OK;
        return fmi2OK;
    }
    return fmi2Discard;
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    Instance *inst = (Instance *)c;
    if (!inst || !value) return fmi2Error;
    if (s == fmi2LastSuccessfulTime) {
        *value = inst->s.time;
        return fmi2OK;
    }
    return fmi2Discard;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    (void)s; (void)value;
    return c ? fmi2Discard : fmi2Error;
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    Instance *inst = (Instance *)c;
    if (!inst || !value) return fmi2Error;
    if (s == fmi2Terminated) {
        *value = fmi2False; /* the FMU never asks to end the simulation */
        return fmi2OK;
    }
    return fmi2Discard;
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    (void)s; (void)value;
    return c ? fmi2Discard : fmi2Error;
}
