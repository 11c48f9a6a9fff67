//! MuJoCo's C library, loaded at run time (`dlopen`), and the few calls and fields motionkit
//! uses: load an MJCF file, make per-environment data, step, recompute kinematics, read body
//! poses and velocities, contacts and their forces, and MuJoCo's own warning counters.
//!
//! The struct fields are read at the byte offsets of [`super::layout`], generated from the
//! headers of the pinned version ([`PINNED_VERSION`]); a library of another version is refused
//! at load, so those offsets are never applied to a layout they were not made for.

use std::ffi::{CStr, CString, c_char, c_int, c_void};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use super::layout as L;
use crate::{Error, Result};

/// The MuJoCo release the bindings were generated for (`mujoco-core` wheel on PyPI).
pub const PINNED_VERSION: &str = "4.2.0";
/// The file name of the library inside the wheel (and in `MOTIONKIT_HOME/mujoco/`).
pub const LIBRARY_FILE: &str = "libmujoco.so.4.2.0";

type Mjm = *mut c_void;
type Mjd = *mut c_void;

type VersionFn = unsafe extern "C" fn() -> c_int;
type LoadXmlFn = unsafe extern "C" fn(*const c_char, *const c_void, *mut c_char, c_int) -> Mjm;
type FreeFn = unsafe extern "C" fn(*mut c_void);
type MakeDataFn = unsafe extern "C" fn(Mjm) -> Mjd;
type ModelDataFn = unsafe extern "C" fn(Mjm, Mjd);
type ObjectVelocityFn = unsafe extern "C" fn(Mjm, Mjd, c_int, c_int, *mut f64, c_int);
type ContactForceFn = unsafe extern "C" fn(Mjm, Mjd, c_int, *mut f64);

/// The resolved entry points of one loaded library.
struct Api {
    _handle: *mut c_void,
    version: VersionFn,
    load_xml: LoadXmlFn,
    delete_model: FreeFn,
    make_data: MakeDataFn,
    delete_data: FreeFn,
    reset_data: ModelDataFn,
    step: ModelDataFn,
    forward: ModelDataFn,
    kinematics: ModelDataFn,
    com_pos: ModelDataFn,
    com_vel: ModelDataFn,
    object_velocity: ObjectVelocityFn,
    contact_force: ContactForceFn,
}

// SAFETY: the handle and function pointers are immutable after loading; MuJoCo's functions
// are thread-safe for distinct mjData objects sharing one const mjModel.
unsafe impl Send for Api {}
unsafe impl Sync for Api {}

/// A loaded MuJoCo library. Cheap to clone.
#[derive(Clone)]
pub struct MuJoCo {
    api: Arc<Api>,
    path: PathBuf,
}

impl std::fmt::Debug for MuJoCo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "MuJoCo({})", self.path.display())
    }
}

fn dl_error() -> String {
    // SAFETY: dlerror returns null or a NUL-terminated string owned by libc.
    let e = unsafe { libc::dlerror() };
    if e.is_null() {
        "unknown error".into()
    } else {
        // SAFETY: non-null, NUL-terminated (see above).
        unsafe { CStr::from_ptr(e) }.to_string_lossy().into_owned()
    }
}

impl MuJoCo {
    /// Load the library at `path` and check that it is the pinned version.
    pub fn open(path: &Path) -> Result<MuJoCo> {
        let c = CString::new(path.as_os_str().as_encoded_bytes())
            .map_err(|_| Error::invalid(path.display(), "path holds a NUL byte"))?;
        // SAFETY: a valid C string; RTLD_NOW resolves every symbol before we call any.
        let handle = unsafe { libc::dlopen(c.as_ptr(), libc::RTLD_NOW | libc::RTLD_LOCAL) };
        if handle.is_null() {
            return Err(Error::External(format!(
                "{}: cannot load MuJoCo: {}",
                path.display(),
                dl_error()
            )));
        }
        macro_rules! sym {
            ($name:literal, $t:ty) => {{
                let name = CString::new($name).expect("static symbol name");
                // SAFETY: handle is a live library handle.
                let p = unsafe { libc::dlsym(handle, name.as_ptr()) };
                if p.is_null() {
                    return Err(Error::External(format!(
                        "{}: not a MuJoCo library (no symbol {})",
                        path.display(),
                        $name
                    )));
                }
                // SAFETY: the symbol is MuJoCo's C function of the signature declared in
                // `Api` (mujoco.h of the pinned version; the version is checked below).
                unsafe { std::mem::transmute::<*mut c_void, $t>(p) }
            }};
        }
        let api = Api {
            _handle: handle,
            version: sym!("mj_version", VersionFn),
            load_xml: sym!("mj_loadXML", LoadXmlFn),
            delete_model: sym!("mj_deleteModel", FreeFn),
            make_data: sym!("mj_makeData", MakeDataFn),
            delete_data: sym!("mj_deleteData", FreeFn),
            reset_data: sym!("mj_resetData", ModelDataFn),
            step: sym!("mj_step", ModelDataFn),
            forward: sym!("mj_forward", ModelDataFn),
            kinematics: sym!("mj_kinematics", ModelDataFn),
            com_pos: sym!("mj_comPos", ModelDataFn),
            com_vel: sym!("mj_comVel", ModelDataFn),
            object_velocity: sym!("mj_objectVelocity", ObjectVelocityFn),
            contact_force: sym!("mj_contactForce", ContactForceFn),
        };
        // SAFETY: mj_version takes nothing and returns an int.
        let v = unsafe { (api.version)() };
        if v != L::VERSION {
            return Err(Error::External(format!(
                "{}: MuJoCo {} found, motionkit's bindings are for {PINNED_VERSION} \
                 (run `motionkit pacer setup`, or set MUJOCO_LIB to a {PINNED_VERSION} library)",
                path.display(),
                version_text(v)
            )));
        }
        // MuJoCo prints its warnings (a bad number in the accelerations, too many contacts) to
        // stdout; motionkit reads the counters instead (`Data::bad_acceleration_count`), which
        // the environments turn into counted episode ends, so the text is dropped.
        let hook = CString::new("mju_user_warning").expect("static symbol name");
        // SAFETY: handle is live; the symbol, when present, is MuJoCo's global
        // `void (*mju_user_warning)(const char*)`, which it calls instead of printing.
        unsafe {
            let slot = libc::dlsym(handle, hook.as_ptr()) as *mut Option<WarningFn>;
            if !slot.is_null() {
                *slot = Some(quiet_warning);
            }
        }
        Ok(MuJoCo { api: Arc::new(api), path: path.to_path_buf() })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn version(&self) -> String {
        // SAFETY: see `open`.
        version_text(unsafe { (self.api.version)() })
    }

    /// Compile an MJCF file.
    pub fn load_xml(&self, path: &Path) -> Result<Model> {
        let c = CString::new(path.as_os_str().as_encoded_bytes())
            .map_err(|_| Error::invalid(path.display(), "path holds a NUL byte"))?;
        let mut err = vec![0 as c_char; 1000];
        // SAFETY: valid C string, no virtual file system, an error buffer of the given size.
        let m =
            unsafe { (self.api.load_xml)(c.as_ptr(), std::ptr::null(), err.as_mut_ptr(), 1000) };
        if m.is_null() {
            // SAFETY: MuJoCo writes a NUL-terminated message into the buffer.
            let msg = unsafe { CStr::from_ptr(err.as_ptr()) }.to_string_lossy().into_owned();
            return Err(Error::invalid(path.display(), format!("MuJoCo cannot load it: {msg}")));
        }
        Ok(Model { lib: self.clone(), raw: m })
    }

    /// Compile MJCF text (written to a scratch file of its own, which MuJoCo reads; calls from
    /// several threads at once each get theirs).
    pub fn load_xml_text(&self, xml: &str) -> Result<Model> {
        static CALLS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        let call = CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let prefix = format!("mjcf{call}");
        let scratch = motionkit_base::fs::ScratchPath::file(&prefix, "model.xml", xml.as_bytes())?;
        self.load_xml(scratch.path())
    }
}

type WarningFn = unsafe extern "C" fn(*const c_char);

/// MuJoCo's warning hook: the text is dropped (the counters carry the information).
unsafe extern "C" fn quiet_warning(_message: *const c_char) {}

fn version_text(v: i32) -> String {
    format!("{}.{}.{}", v / 1_000_000, (v / 1000) % 1000, v % 1000)
}

/// A compiled model (`mjModel`), shared read-only by every environment's [`Data`].
pub struct Model {
    lib: MuJoCo,
    raw: Mjm,
}

// SAFETY: after compilation the model is only read (every call takes `const mjModel*`).
unsafe impl Send for Model {}
unsafe impl Sync for Model {}

impl Drop for Model {
    fn drop(&mut self) {
        // SAFETY: the model was made by mj_loadXML and is dropped once.
        unsafe { (self.lib.api.delete_model)(self.raw) }
    }
}

/// Read a `T` at byte `offset` of a MuJoCo struct.
///
/// # Safety
/// `base` points at a live struct of the pinned layout and `offset` is a field of type `T`.
unsafe fn field<T: Copy>(base: *const c_void, offset: usize) -> T {
    // SAFETY: by the caller's contract.
    unsafe { std::ptr::read_unaligned((base as *const u8).add(offset) as *const T) }
}

impl Model {
    fn size(&self, offset: usize) -> usize {
        // SAFETY: the size fields are mjtSize (i64) at the layout's offsets.
        unsafe { field::<i64>(self.raw, offset) as usize }
    }
    pub fn nq(&self) -> usize {
        self.size(L::MODEL_nq)
    }
    pub fn nv(&self) -> usize {
        self.size(L::MODEL_nv)
    }
    pub fn nu(&self) -> usize {
        self.size(L::MODEL_nu)
    }
    pub fn nbody(&self) -> usize {
        self.size(L::MODEL_nbody)
    }
    pub fn ngeom(&self) -> usize {
        self.size(L::MODEL_ngeom)
    }
    pub fn timestep(&self) -> f64 {
        // SAFETY: opt.timestep is an mjtNum inside mjModel.
        unsafe { field::<f64>(self.raw, L::MODEL_opt + L::OPTION_timestep) }
    }
    /// A model array of `len` values of `T` (pointer field at `offset`).
    fn array<T: Copy>(&self, offset: usize, len: usize) -> &[T] {
        // SAFETY: the pointer field holds an array of `len` Ts owned by the model, which lives
        // as long as `self`.
        unsafe { std::slice::from_raw_parts(field::<*const T>(self.raw, offset), len) }
    }
    /// Mass of each body (`nbody`; body 0 is the world).
    pub fn body_mass(&self) -> &[f64] {
        self.array(L::MODEL_body_mass, self.nbody())
    }
    /// Principal inertia of each body (`nbody x 3`).
    pub fn body_inertia(&self) -> &[f64] {
        self.array(L::MODEL_body_inertia, self.nbody() * 3)
    }
    pub fn body_parent(&self) -> &[i32] {
        self.array(L::MODEL_body_parentid, self.nbody())
    }
    /// Position of each body in its parent's frame (`nbody x 3`).
    pub fn body_pos(&self) -> &[f64] {
        self.array(L::MODEL_body_pos, self.nbody() * 3)
    }
    pub fn geom_body(&self) -> &[i32] {
        self.array(L::MODEL_geom_bodyid, self.ngeom())
    }
}

/// The state of one simulation (`mjData`) of a [`Model`].
pub struct Data {
    model: Arc<Model>,
    raw: Mjd,
}

// SAFETY: an mjData is owned by one `Data` and used from one thread at a time (`&mut self`).
unsafe impl Send for Data {}

impl Drop for Data {
    fn drop(&mut self) {
        // SAFETY: made by mj_makeData, dropped once.
        unsafe { (self.model.lib.api.delete_data)(self.raw) }
    }
}

/// One contact between two bodies, with the normal force between them (newtons, >= 0).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Contact {
    pub body: [usize; 2],
    pub normal_force: f64,
}

impl Data {
    pub fn new(model: &Arc<Model>) -> Result<Data> {
        // SAFETY: a live model.
        let raw = unsafe { (model.lib.api.make_data)(model.raw) };
        if raw.is_null() {
            return Err(Error::External("MuJoCo could not allocate mjData".into()));
        }
        Ok(Data { model: model.clone(), raw })
    }

    pub fn model(&self) -> &Arc<Model> {
        &self.model
    }

    fn api(&self) -> &Api {
        &self.model.lib.api
    }

    fn slice(&self, offset: usize, len: usize) -> &[f64] {
        // SAFETY: a pointer field of mjData holding `len` mjtNums, owned by the data.
        unsafe { std::slice::from_raw_parts(field::<*const f64>(self.raw, offset), len) }
    }

    fn slice_mut(&mut self, offset: usize, len: usize) -> &mut [f64] {
        // SAFETY: as `slice`, and `&mut self` makes the access exclusive.
        unsafe { std::slice::from_raw_parts_mut(field::<*mut f64>(self.raw, offset), len) }
    }

    pub fn qpos(&self) -> &[f64] {
        self.slice(L::DATA_qpos, self.model.nq())
    }
    pub fn qpos_mut(&mut self) -> &mut [f64] {
        let n = self.model.nq();
        self.slice_mut(L::DATA_qpos, n)
    }
    pub fn qvel(&self) -> &[f64] {
        self.slice(L::DATA_qvel, self.model.nv())
    }
    pub fn qvel_mut(&mut self) -> &mut [f64] {
        let n = self.model.nv();
        self.slice_mut(L::DATA_qvel, n)
    }
    pub fn ctrl_mut(&mut self) -> &mut [f64] {
        let n = self.model.nu();
        self.slice_mut(L::DATA_ctrl, n)
    }
    /// Actuator forces of the last step (`nu`; one scalar per hinge actuator).
    pub fn actuator_force(&self) -> &[f64] {
        self.slice(L::DATA_actuator_force, self.model.nu())
    }
    /// World position of each body frame (`nbody x 3`).
    pub fn xpos(&self) -> &[f64] {
        self.slice(L::DATA_xpos, self.model.nbody() * 3)
    }
    /// World orientation of each body frame as quaternions `w, x, y, z` (`nbody x 4`).
    pub fn xquat(&self) -> &[f64] {
        self.slice(L::DATA_xquat, self.model.nbody() * 4)
    }
    pub fn time(&self) -> f64 {
        // SAFETY: d->time is an mjtNum.
        unsafe { field::<f64>(self.raw, L::DATA_time) }
    }

    /// How often MuJoCo found a bad number in the accelerations (and reset the state).
    pub fn bad_acceleration_count(&self) -> i32 {
        // SAFETY: d->warning[mjWARN_BADQACC].number is an int.
        unsafe {
            field::<c_int>(
                self.raw,
                L::DATA_warning + L::WARN_BADQACC * L::WARNING_SIZE + L::WARNING_number,
            )
        }
    }

    pub fn reset(&mut self) {
        // SAFETY: live model and data.
        unsafe { (self.api().reset_data)(self.model.raw, self.raw) }
    }

    /// `count` physics steps.
    pub fn step(&mut self, count: usize) {
        for _ in 0..count {
            // SAFETY: live model and data.
            unsafe { (self.api().step)(self.model.raw, self.raw) }
        }
    }

    /// Full forward dynamics at the current state (no integration).
    pub fn forward(&mut self) {
        // SAFETY: live model and data.
        unsafe { (self.api().forward)(self.model.raw, self.raw) }
    }

    /// Body poses and com-based velocities of the current `qpos`, `qvel` (what
    /// [`Self::body_velocity`] reads), without the dynamics.
    pub fn kinematics(&mut self) {
        let api = self.api();
        // SAFETY: live model and data.
        unsafe {
            (api.kinematics)(self.model.raw, self.raw);
            (api.com_pos)(self.model.raw, self.raw);
            (api.com_vel)(self.model.raw, self.raw);
        }
    }

    /// A body's velocity at its frame origin in world axes: `[angular (3), linear (3)]`.
    pub fn body_velocity(&self, body: usize) -> [f64; 6] {
        let mut v = [0.0; 6];
        // SAFETY: live model and data, a body index < nbody (checked), a 6-element buffer.
        assert!(body < self.model.nbody(), "body {body} out of range");
        unsafe {
            (self.api().object_velocity)(
                self.model.raw,
                self.raw,
                L::OBJ_BODY,
                body as c_int,
                v.as_mut_ptr(),
                0,
            )
        };
        v
    }

    /// The contacts of the last step with the bodies of their geoms and their normal forces.
    pub fn contacts(&self) -> Vec<Contact> {
        // SAFETY: d->ncon is an int.
        let n = unsafe { field::<c_int>(self.raw, L::DATA_ncon) }.max(0) as usize;
        // SAFETY: d->contact points at ncon mjContact records.
        let base = unsafe { field::<*const u8>(self.raw, L::DATA_contact) };
        let geom_body = self.model.geom_body();
        (0..n)
            .map(|i| {
                // SAFETY: record i of ncon, geom ids at the layout's offset.
                let geoms: [c_int; 2] = unsafe {
                    field(base.add(i * L::CONTACT_SIZE) as *const c_void, L::CONTACT_geom)
                };
                let mut f = [0.0; 6];
                // SAFETY: contact i < ncon, a 6-element buffer.
                unsafe {
                    (self.api().contact_force)(self.model.raw, self.raw, i as c_int, f.as_mut_ptr())
                };
                let body = |g: c_int| if g < 0 { 0 } else { geom_body[g as usize] as usize };
                Contact { body: [body(geoms[0]), body(geoms[1])], normal_force: f[0].abs() }
            })
            .collect()
    }
}
