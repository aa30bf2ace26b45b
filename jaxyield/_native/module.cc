// The Python extension module jaxyield._native._kernels: it hands the FFI handlers of the
// kernels (thermal_queue.cc, athermal_queue.cc, athermal_rebuild.cc, struct_solve.cc) to Python as capsules, for jax.ffi.register_ffi_target.
// Built with the package (setup.py) against the stable ABI, so one wheel serves every
// Python from 3.10 on.

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include "xla/ffi/api/c_api.h"

extern "C" XLA_FFI_Error* JyThermalQueue(XLA_FFI_CallFrame* call_frame);
extern "C" XLA_FFI_Error* JyAthermalQueue(XLA_FFI_CallFrame* call_frame);
extern "C" XLA_FFI_Error* JyWriteBack(XLA_FFI_CallFrame* call_frame);
extern "C" XLA_FFI_Error* JyNearScan(XLA_FFI_CallFrame* call_frame);
extern "C" XLA_FFI_Error* JyNearFill(XLA_FFI_CallFrame* call_frame);
extern "C" XLA_FFI_Error* JyStructFactor(XLA_FFI_CallFrame* call_frame);
extern "C" XLA_FFI_Error* JyStructSolve(XLA_FFI_CallFrame* call_frame);

#ifndef JY_JAXLIB_VERSION
#define JY_JAXLIB_VERSION "unknown"
#endif

static struct PyModuleDef kernels_module = {
    PyModuleDef_HEAD_INIT, "_kernels",
    "FFI handlers of jaxyield's native kernels (the yield queues of the fast ensemble stepper: "
    "thermal_queue for SGR ageing, athermal_queue for the EPM and SGR at x = 0; write_back, near_scan "
    "and near_fill: the athermal watch-list rebuild; struct_factor and struct_solve: the fluidity "
    "model's implicit-stage solve).", -1, nullptr,
};

PyMODINIT_FUNC PyInit__kernels(void) {
  PyObject* m = PyModule_Create(&kernels_module);
  if (m == nullptr) return nullptr;
  const struct { const char* name; void* fn; } handlers[] = {
      {"thermal_queue", reinterpret_cast<void*>(&JyThermalQueue)},
      {"athermal_queue", reinterpret_cast<void*>(&JyAthermalQueue)},
      {"write_back", reinterpret_cast<void*>(&JyWriteBack)},
      {"near_scan", reinterpret_cast<void*>(&JyNearScan)},
      {"near_fill", reinterpret_cast<void*>(&JyNearFill)},
      {"struct_factor", reinterpret_cast<void*>(&JyStructFactor)},
      {"struct_solve", reinterpret_cast<void*>(&JyStructSolve)},
  };
  for (const auto& hd : handlers) {
    PyObject* cap = PyCapsule_New(hd.fn, nullptr, nullptr);
    if (cap == nullptr || PyModule_AddObject(m, hd.name, cap) < 0) {
      Py_XDECREF(cap);
      Py_DECREF(m);
      return nullptr;
    }
  }
  // the jaxlib whose FFI headers the handlers were compiled against
  if (PyModule_AddStringConstant(m, "jaxlib_version", JY_JAXLIB_VERSION) < 0) {
    Py_DECREF(m);
    return nullptr;
  }
  return m;
}
