// ksapr — dataset pose (right-handed, camera-to-world) → Unity pose (left-handed, Y up, camera looks +Z).
// Same function as ksapr.unity_bridge.pose_conversion (Python); a test compares both.
//   R_unity = S · R · C,  t_unity = S · t,  S = diag(1, -1, 1),
//   C = diag(1, -1, 1) for OpenCV camera axes, diag(1, 1, -1) for OpenGL camera axes.
using System;

namespace KsApr
{
    public static class PoseConversion
    {
        /// <param name="t">dataset position (x, y, z)</param>
        /// <param name="q">dataset quaternion (w, x, y, z), camera-to-world</param>
        /// <param name="cameraAxes">"opencv" or "opengl" (the database's camera_axes)</param>
        /// <param name="position">Unity position (x, y, z)</param>
        /// <param name="rotation">Unity quaternion (x, y, z, w), w >= 0</param>
        public static void DatasetToUnity(double[] t, double[] q, string cameraAxes, out double[] position, out double[] rotation)
        {
            double cy, cz;
            if (cameraAxes == "opencv") { cy = -1; cz = 1; }
            else if (cameraAxes == "opengl") { cy = 1; cz = -1; }
            else throw new ArgumentException("cameraAxes must be opencv or opengl, got " + cameraAxes);
            double n = Math.Sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
            if (!(n > 1e-12)) throw new ArgumentException("zero or non-finite quaternion");
            double w = q[0] / n, x = q[1] / n, y = q[2] / n, z = q[3] / n;
            var r = new double[3, 3] {
                { 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y) },
                { 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x) },
                { 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y) } };
            double[] s = { 1, -1, 1 }, c = { 1, cy, cz };
            var m = new double[3, 3];
            for (int i = 0; i < 3; i++)
                for (int j = 0; j < 3; j++)
                    m[i, j] = s[i] * r[i, j] * c[j];
            position = new[] { t[0], -t[1], t[2] };
            double[] wxyz = MatrixToQuaternion(m);
            rotation = new[] { wxyz[1], wxyz[2], wxyz[3], wxyz[0] };
        }

        /// Shepperd's method, largest pivot, w >= 0 — as ksapr.pose.matrix_to_quat.
        public static double[] MatrixToQuaternion(double[,] m)
        {
            double[] cand = {
                1 + m[0, 0] + m[1, 1] + m[2, 2], 1 + m[0, 0] - m[1, 1] - m[2, 2],
                1 - m[0, 0] + m[1, 1] - m[2, 2], 1 - m[0, 0] - m[1, 1] + m[2, 2] };
            int p = 0;
            for (int i = 1; i < 4; i++) if (cand[i] > cand[p]) p = i;
            double s = 2.0 * Math.Sqrt(Math.Max(cand[p], 1e-300));
            double[] q;
            switch (p)
            {
                case 0: q = new[] { s / 4, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s }; break;
                case 1: q = new[] { (m[2, 1] - m[1, 2]) / s, s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s }; break;
                case 2: q = new[] { (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s }; break;
                default: q = new[] { (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4 }; break;
            }
            double n = Math.Sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
            double sign = q[0] < 0 ? -1 : 1;
            for (int i = 0; i < 4; i++) q[i] = sign * q[i] / n;
            return q;
        }

#if UNITY_5_3_OR_NEWER
        public static void DatasetToUnity(double[] t, double[] q, string cameraAxes,
                                          out UnityEngine.Vector3 position, out UnityEngine.Quaternion rotation)
        {
            DatasetToUnity(t, q, cameraAxes, out double[] p, out double[] r);
            position = new UnityEngine.Vector3((float)p[0], (float)p[1], (float)p[2]);
            rotation = new UnityEngine.Quaternion((float)r[0], (float)r[1], (float)r[2], (float)r[3]);
        }
#endif
    }
}
