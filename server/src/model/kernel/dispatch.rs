//! CPU-feature dispatch: which instruction set the kernel's loops are compiled for.
//!
//! The kernel's vectorised loops are written once, as plain (auto-vectorising) Rust, and
//! compiled several times: for AVX-512F + FMA, for AVX2 + FMA and for the baseline
//! target. [`isa`] picks one per process, the first time it is asked, so that every call
//! of every dispatched function on one machine takes the same path (results are
//! reproducible run to run). `simd_dispatch!` generates the `#[target_feature]` builds of a body and the `match` on [`isa`] that
//! calls the right one; code with hand-written intrinsics (the packed kernel) records the
//! [`isa`] it was packed for and matches on that.
//!
//! `FORESIGHT_ISA=avx2` or `FORESIGHT_ISA=generic` in the environment, read once at
//! detection, forces a lower path (to compare paths or reproduce another machine's
//! results); a path the CPU lacks is never chosen.

use std::sync::OnceLock;

/// Environment variable that caps [`isa`] (`avx512`, `avx2` or `generic`).
pub const ISA_ENV: &str = "FORESIGHT_ISA";

/// An instruction set the kernel has builds for, ordered from the least to the most
/// capable (`Generic < Avx2 < Avx512`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Isa {
    /// The compilation target's baseline (no run-time features; no fused multiply-add).
    Generic,
    /// AVX2 and FMA: also the packed inference kernel's AVX2 build.
    Avx2,
    /// AVX-512F and FMA: also the packed inference kernel's AVX-512 build
    /// ([`PackedNets`](crate::model::kernel::PackedNets)).
    Avx512,
}

impl Isa {
    /// The best instruction set this CPU supports, ignoring [`ISA_ENV`].
    pub fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            if has!("avx512f") && has!("avx2") && has!("fma") {
                return Isa::Avx512;
            }
            if has!("avx2") && has!("fma") {
                return Isa::Avx2;
            }
        }
        Isa::Generic
    }

    /// The value of [`ISA_ENV`] that selects this instruction set.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Generic => "generic",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
        }
    }

    /// How predictions and rollouts run on this path, for benchmark tables: the packed
    /// kernel's build, or sgemm on the generic path.
    pub fn inference_path(self) -> &'static str {
        match self {
            Isa::Generic => "generic (sgemm)",
            Isa::Avx2 => "avx2 (packed kernel)",
            Isa::Avx512 => "avx512 (packed kernel)",
        }
    }

    /// The instruction set named `s` (as [`Isa::name`] spells it, any case).
    pub fn parse(s: &str) -> Option<Self> {
        [Isa::Generic, Isa::Avx2, Isa::Avx512]
            .into_iter()
            .find(|i| s.trim().eq_ignore_ascii_case(i.name()))
    }

    /// `detected` capped by the request `env` (the value of [`ISA_ENV`], if set): never
    /// more than the CPU has; an unknown request is ignored.
    fn capped(detected: Self, env: Option<&str>) -> Self {
        match env.map(|s| (s, Isa::parse(s))) {
            Some((_, Some(want))) => want.min(detected),
            Some((s, None)) => {
                tracing::warn!(
                    "{ISA_ENV}={s:?} is not one of generic, avx2, avx512; using {}",
                    detected.name()
                );
                detected
            }
            None => detected,
        }
    }
}

/// The instruction set every dispatched function of this process uses: [`Isa::detect`],
/// lowered by [`ISA_ENV`] if set. Determined on the first call, then constant.
#[inline]
pub fn isa() -> Isa {
    static ISA: OnceLock<Isa> = OnceLock::new();
    *ISA.get_or_init(|| {
        let env = std::env::var(ISA_ENV).ok();
        Isa::capped(Isa::detect(), env.as_deref())
    })
}

/// Defines a function whose body is compiled for every [`Isa`] and runs in the build of
/// [`isa()`]. The body is written once; the macro wraps it in an `#[inline(always)]`
/// inner function, in `#[target_feature]` wrappers for AVX-512F + FMA and AVX2 + FMA, and
/// in a `match` on [`isa()`]:
///
/// ```ignore
/// simd_dispatch! {
///     /// Docs of the public function.
///     pub fn scale(x: &mut [f32], s: f32) {
///         x.iter_mut().for_each(|v| *v *= s);
///     }
/// }
/// ```
///
/// A body may instead take a `const NAME: bool` parameter
/// (`pub fn f<const FMA: bool>(…)`): it is `true` in the AVX builds and `false` in the
/// baseline build, for bodies that fuse multiply-adds where the CPU has them (and so give
/// different last bits on the baseline build). Without it the bits are the same in every
/// build (the compiler never fuses on its own).
///
/// Arguments must be plain identifiers. The wrappers are `unsafe` only because of
/// `#[target_feature]`; they are called only after [`isa()`] confirmed the features.
macro_rules! simd_dispatch {
    (
        @call [$($fast:tt)*], [$($base:tt)*], ($($arg:ident : $ty:ty),*)
            $(-> $ret:ty)?
    ) => {{
        #[cfg(target_arch = "x86_64")]
        {
            #[target_feature(enable = "avx512f,fma")]
            unsafe fn avx512($($arg: $ty),*) $(-> $ret)? {
                $($fast)*($($arg),*)
            }
            #[target_feature(enable = "avx2,fma")]
            unsafe fn avx2($($arg: $ty),*) $(-> $ret)? {
                $($fast)*($($arg),*)
            }
            match $crate::model::kernel::dispatch::isa() {
                // SAFETY: `isa()` only reports features the CPU has.
                $crate::model::kernel::dispatch::Isa::Avx512 => return unsafe { avx512($($arg),*) },
                // SAFETY: as above.
                $crate::model::kernel::dispatch::Isa::Avx2 => return unsafe { avx2($($arg),*) },
                $crate::model::kernel::dispatch::Isa::Generic => {}
            }
        }
        $($base)*($($arg),*)
    }};
    (
        $(#[$attr:meta])*
        $vis:vis fn $name:ident <const $fma:ident : bool> ($($arg:ident : $ty:ty),* $(,)?)
            $(-> $ret:ty)? $body:block
    ) => {
        $(#[$attr])*
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            fn body<const $fma: bool>($($arg: $ty),*) $(-> $ret)? $body
            $crate::model::kernel::dispatch::simd_dispatch!(
                @call [body::<true>], [body::<false>], ($($arg : $ty),*) $(-> $ret)?
            )
        }
    };
    (
        $(#[$attr:meta])*
        $vis:vis fn $name:ident ($($arg:ident : $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block
    ) => {
        $(#[$attr])*
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            fn body($($arg: $ty),*) $(-> $ret)? $body
            $crate::model::kernel::dispatch::simd_dispatch!(
                @call [body], [body], ($($arg : $ty),*) $(-> $ret)?
            )
        }
    };
}
pub(crate) use simd_dispatch;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_environment_only_lowers_the_isa() {
        use Isa::*;
        for detected in [Generic, Avx2, Avx512] {
            assert_eq!(Isa::capped(detected, None), detected);
            assert_eq!(Isa::capped(detected, Some("generic")), Generic);
            assert_eq!(Isa::capped(detected, Some(" AVX2 ")), Avx2.min(detected));
            assert_eq!(Isa::capped(detected, Some("avx512")), detected);
            assert_eq!(Isa::capped(detected, Some("sse9")), detected);
        }
        assert!(isa() <= Isa::detect());
        for i in [Generic, Avx2, Avx512] {
            assert_eq!(Isa::parse(i.name()), Some(i));
        }
    }
}
