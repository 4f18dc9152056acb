"""Software prefetch for numba kernels (LLVM's llvm.prefetch intrinsic).

prefetch_read(a, i) / prefetch_write(a, i) ask the CPU to bring the cache line holding a[i]
into all cache levels, for a later load or store. They never fault (an index outside the
array is harmless) and do nothing to the results. Used by the generated stream-collide
kernels (codegen.next_run_prefetch_lines) and by the kernels over scattered cells (the
interface, the wall links), for a cell a few ahead in their lists.
"""
from llvmlite import ir
from numba import types
from numba.core import cgutils
from numba.extending import intrinsic


def _prefetch(rw: int):
    @intrinsic
    def prefetch(typingctx, arr, idx):
        sig = types.void(arr, idx)

        def codegen(context, builder, signature, args):
            aryty = signature.args[0]
            ary = context.make_array(aryty)(context, builder, args[0])
            ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]], wraparound=False,
                                           boundscheck=False)
            i8p = ir.IntType(8).as_pointer()
            i32 = ir.IntType(32)
            fnty = ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32])
            fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.prefetch.p0")
            # (address, read 0 / write 1, locality 3 = keep in all levels, data cache)
            builder.call(fn, [builder.bitcast(ptr, i8p), ir.Constant(i32, rw), ir.Constant(i32, 3),
                              ir.Constant(i32, 1)])
            return context.get_dummy_value()

        return sig, codegen

    return prefetch


prefetch_read = _prefetch(0)
prefetch_write = _prefetch(1)
