// ksapr — pose-based retrieval, KS-APR paper Algorithm 1, exactly as the Python runtime
// (ksapr.runtime.retrieval.retrieve_literal): candidates within dTh of the predicted position; of
// those, the smallest plain Euclidean distance between unit quaternions; the paper's "<=" makes the
// LAST of equal minima win.  Returns -1 when no database pose is within dTh.
using System;

namespace KsApr
{
    public static class KsAprRetrieval
    {
        /// <param name="positions">database positions, 3 floats per image</param>
        /// <param name="rotations">database quaternions (w, x, y, z), 4 floats per image</param>
        /// <param name="t">predicted position</param>
        /// <param name="q">predicted quaternion (w, x, y, z), any norm</param>
        public static int Retrieve(float[] positions, float[] rotations, double[] t, double[] q, double dTh,
                                   bool signInvariant = false)
        {
            double n = Math.Sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
            if (!(n >= 1e-12) || double.IsInfinity(n)) throw new ArgumentException("zero or non-finite quaternion");
            double qw = q[0] / n, qx = q[1] / n, qy = q[2] / n, qz = q[3] / n;
            int count = positions.Length / 3, best = -1;
            double bestDist = double.PositiveInfinity;
            for (int i = 0; i < count; i++)
            {
                double dx = t[0] - positions[3 * i], dy = t[1] - positions[3 * i + 1], dz = t[2] - positions[3 * i + 2];
                if (!(Math.Sqrt(dx * dx + dy * dy + dz * dz) <= dTh)) continue;
                double r0 = rotations[4 * i], r1 = rotations[4 * i + 1], r2 = rotations[4 * i + 2], r3 = rotations[4 * i + 3];
                double a0 = qw - r0, a1 = qx - r1, a2 = qy - r2, a3 = qz - r3;
                double dist = Math.Sqrt(a0 * a0 + a1 * a1 + a2 * a2 + a3 * a3);
                if (signInvariant)
                {
                    double b0 = qw + r0, b1 = qx + r1, b2 = qy + r2, b3 = qz + r3;
                    dist = Math.Min(dist, Math.Sqrt(b0 * b0 + b1 * b1 + b2 * b2 + b3 * b3));
                }
                if (dist <= bestDist) { bestDist = dist; best = i; }
            }
            return best;
        }
    }
}
