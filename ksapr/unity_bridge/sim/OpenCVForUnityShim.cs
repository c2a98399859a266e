// ksapr — the subset of the OpenCV for Unity 3.x API (Enox Software) that the bundle's scripts use,
// implemented on native OpenCV through libksapr_cv_shim.so (P/Invoke), so that the very scripts that
// ship run under mono with real OpenCV.  Namespaces, class and method names and signatures follow the
// vendor's reference ("OpenCV for Unity 3.0.2" class reference, enoxsoftware.github.io/OpenCVForUnity/
// doc/html: CoreModule.Mat, Features2dModule.SIFT / Feature2D / DescriptorMatcher, ImgcodecsModule.
// Imgcodecs, ImgprocModule.Imgproc), which mirror OpenCV's Java bindings.  Not shipped in the bundle.
using System;
using System.Collections.Generic;
using System.Runtime.InteropServices;

namespace OpenCVForUnity.CoreModule
{
    internal static class Native
    {
        const string L = "ksapr_cv_shim";
        [DllImport(L)] public static extern IntPtr ks_version();
        [DllImport(L)] public static extern IntPtr ks_last_error();
        [DllImport(L)] public static extern IntPtr ks_mat_new();
        [DllImport(L)] public static extern IntPtr ks_mat_new_size(int rows, int cols, int type);
        [DllImport(L)] public static extern void ks_mat_free(IntPtr m);
        [DllImport(L)] public static extern int ks_mat_rows(IntPtr m);
        [DllImport(L)] public static extern int ks_mat_cols(IntPtr m);
        [DllImport(L)] public static extern int ks_mat_type(IntPtr m);
        [DllImport(L)] public static extern long ks_mat_total_bytes(IntPtr m);
        [DllImport(L)] public static extern IntPtr ks_mat_clone(IntPtr m);
        [DllImport(L)] public static extern IntPtr ks_mat_roi(IntPtr m, int x, int y, int w, int h);
        [DllImport(L)] public static extern int ks_mat_get(IntPtr m, int row, int col, byte[] o, long n);
        [DllImport(L)] public static extern int ks_mat_get(IntPtr m, int row, int col, float[] o, long n);
        [DllImport(L)] public static extern int ks_mat_put(IntPtr m, int row, int col, byte[] i, long n);
        [DllImport(L)] public static extern int ks_mat_put(IntPtr m, int row, int col, float[] i, long n);
        [DllImport(L)] public static extern int ks_mat_convert(IntPtr s, IntPtr d, int type, double alpha, double beta);
        [DllImport(L)] public static extern int ks_imdecode(IntPtr buf, int flags, IntPtr dst);
        [DllImport(L)] public static extern int ks_imread(string path, int flags, IntPtr dst);
        [DllImport(L)] public static extern int ks_cvt_color(IntPtr s, IntPtr d, int code);
        [DllImport(L)] public static extern int ks_resize(IntPtr s, IntPtr d, double w, double h, double fx, double fy, int interp);
        [DllImport(L)] public static extern int ks_set_num_threads(int n);
        [DllImport(L)] public static extern IntPtr ks_sift_create(int n, int layers, double contrast, double edge, double sigma);
        [DllImport(L)] public static extern void ks_sift_free(IntPtr s);
        [DllImport(L)] public static extern int ks_sift_detect_and_compute(IntPtr s, IntPtr img, IntPtr mask, IntPtr kp, IntPtr desc);
        [DllImport(L)] public static extern IntPtr ks_matcher_create(int type);
        [DllImport(L)] public static extern void ks_matcher_free(IntPtr m);
        [DllImport(L)] public static extern int ks_knn_match(IntPtr m, IntPtr q, IntPtr t, int k, int[] count, int[] qi, int[] ti, int[] ii, float[] d);

        public static int Check(int rc)
        {
            if (rc < 0) throw new CvException(Marshal.PtrToStringAnsi(ks_last_error()));
            return rc;
        }
    }

    public class CvException : Exception { public CvException(string m) : base(m) { } }

    public static class Core
    {
        /// The native library's version (OpenCVForUnity: Core.VERSION).
        public static string VERSION { get { return Marshal.PtrToStringAnsi(Native.ks_version()); } }
        public static void setNumThreads(int nthreads) { Native.ks_set_num_threads(nthreads); }
    }

    public static class CvType
    {
        public const int CV_8U = 0, CV_32F = 5, CV_8UC1 = 0, CV_8UC3 = 16, CV_8UC4 = 24, CV_32FC1 = 5, CV_32FC3 = 21;
        public static int ELEM_SIZE(int type)
        {
            int depth = type & 7, cn = (type >> 3) + 1;
            return cn * (depth == CV_32F ? 4 : 1);
        }
    }

    public class Size { public double width, height; public Size(double width, double height) { this.width = width; this.height = height; } }

    public class Rect { public int x, y, width, height; public Rect(int x, int y, int width, int height) { this.x = x; this.y = y; this.width = width; this.height = height; } }

    public class Mat : IDisposable
    {
        protected internal IntPtr nativeObj;
        internal Mat(IntPtr p) { if (p == IntPtr.Zero) Native.Check(-1); nativeObj = p; }
        public Mat() : this(Native.ks_mat_new()) { }
        public Mat(int rows, int cols, int type) : this(Native.ks_mat_new_size(rows, cols, type)) { }
        public Mat(Mat m, Rect roi) : this(Native.ks_mat_roi(m.nativeObj, roi.x, roi.y, roi.width, roi.height)) { }
        public IntPtr getNativeObjAddr() { return nativeObj; }
        public int rows() { return Native.ks_mat_rows(nativeObj); }
        public int cols() { return Native.ks_mat_cols(nativeObj); }
        public int type() { return Native.ks_mat_type(nativeObj); }
        public int channels() { return (type() >> 3) + 1; }
        public bool empty() { return rows() == 0 || cols() == 0; }
        public long total() { return (long)rows() * cols(); }
        public Mat clone() { return new Mat(Native.ks_mat_clone(nativeObj)); }
        public int get(int row, int col, byte[] data) { return Native.Check(Native.ks_mat_get(nativeObj, row, col, data, data.Length)); }
        public int get(int row, int col, float[] data) { return Native.Check(Native.ks_mat_get(nativeObj, row, col, data, 4L * data.Length)); }
        public int put(int row, int col, byte[] data) { return Native.Check(Native.ks_mat_put(nativeObj, row, col, data, data.Length)); }
        public int put(int row, int col, float[] data) { return Native.Check(Native.ks_mat_put(nativeObj, row, col, data, 4L * data.Length)); }
        public void convertTo(Mat m, int rtype) { Native.Check(Native.ks_mat_convert(nativeObj, m.nativeObj, rtype, 1.0, 0.0)); }
        public void convertTo(Mat m, int rtype, double alpha) { Native.Check(Native.ks_mat_convert(nativeObj, m.nativeObj, rtype, alpha, 0.0)); }
        public virtual void Dispose() { if (nativeObj != IntPtr.Zero) { Native.ks_mat_free(nativeObj); nativeObj = IntPtr.Zero; } GC.SuppressFinalize(this); }
        ~Mat() { if (nativeObj != IntPtr.Zero) Native.ks_mat_free(nativeObj); }
    }

    public class MatOfByte : Mat
    {
        public MatOfByte() { }
        public MatOfByte(params byte[] a) : base(a.Length, 1, CvType.CV_8UC1) { if (a.Length > 0) put(0, 0, a); }
        public byte[] toArray() { var o = new byte[total()]; if (o.Length > 0) get(0, 0, o); return o; }
    }

    public class KeyPoint { public double x, y; public float size, angle, response; public int octave, class_id; }

    public class MatOfKeyPoint : Mat
    {
        public KeyPoint[] toArray()
        {
            int n = rows();
            var f = new float[7 * n];
            if (n > 0) get(0, 0, f);
            var o = new KeyPoint[n];
            for (int i = 0; i < n; i++)
                o[i] = new KeyPoint { x = f[7 * i], y = f[7 * i + 1], size = f[7 * i + 2], angle = f[7 * i + 3], response = f[7 * i + 4], octave = (int)f[7 * i + 5], class_id = (int)f[7 * i + 6] };
            return o;
        }
    }

    public class DMatch
    {
        public int queryIdx, trainIdx, imgIdx;
        public float distance;
        public DMatch(int queryIdx, int trainIdx, int imgIdx, float distance) { this.queryIdx = queryIdx; this.trainIdx = trainIdx; this.imgIdx = imgIdx; this.distance = distance; }
    }

    public class MatOfDMatch : Mat
    {
        readonly DMatch[] items;
        public MatOfDMatch(params DMatch[] a) { items = a; }
        public DMatch[] toArray() { return (DMatch[])items.Clone(); }
    }
}

namespace OpenCVForUnity.Features2dModule
{
    using OpenCVForUnity.CoreModule;

    public class Feature2D : IDisposable
    {
        protected IntPtr nativeObj;
        public void detectAndCompute(Mat image, Mat mask, MatOfKeyPoint keypoints, Mat descriptors)
        {
            Native.Check(Native.ks_sift_detect_and_compute(nativeObj, image.getNativeObjAddr(), mask == null ? IntPtr.Zero : mask.getNativeObjAddr(),
                keypoints.getNativeObjAddr(), descriptors.getNativeObjAddr()));
        }
        public virtual void Dispose() { if (nativeObj != IntPtr.Zero) { Native.ks_sift_free(nativeObj); nativeObj = IntPtr.Zero; } }
    }

    public class SIFT : Feature2D
    {
        SIFT(IntPtr p) { nativeObj = p; }
        public static SIFT create() { return create(0, 3, 0.04, 10, 1.6); }
        public static SIFT create(int nfeatures, int nOctaveLayers, double contrastThreshold, double edgeThreshold, double sigma)
        {
            IntPtr p = Native.ks_sift_create(nfeatures, nOctaveLayers, contrastThreshold, edgeThreshold, sigma);
            if (p == IntPtr.Zero) Native.Check(-1);
            return new SIFT(p);
        }
    }

    public class DescriptorMatcher : IDisposable
    {
        public const int FLANNBASED = 1, BRUTEFORCE = 2, BRUTEFORCE_L1 = 3, BRUTEFORCE_HAMMING = 4;
        IntPtr nativeObj;
        DescriptorMatcher(IntPtr p) { nativeObj = p; }
        public static DescriptorMatcher create(int matcherType)
        {
            IntPtr p = Native.ks_matcher_create(matcherType);
            if (p == IntPtr.Zero) Native.Check(-1);
            return new DescriptorMatcher(p);
        }
        public void knnMatch(Mat queryDescriptors, Mat trainDescriptors, List<MatOfDMatch> matches, int k)
        {
            matches.Clear();
            int n = queryDescriptors.rows();
            var count = new int[n]; var qi = new int[n * k]; var ti = new int[n * k]; var ii = new int[n * k]; var d = new float[n * k];
            int rows = Native.Check(Native.ks_knn_match(nativeObj, queryDescriptors.getNativeObjAddr(), trainDescriptors.getNativeObjAddr(), k, count, qi, ti, ii, d));
            for (int i = 0; i < rows; i++)
            {
                var m = new DMatch[count[i]];
                for (int j = 0; j < count[i]; j++) m[j] = new DMatch(qi[i * k + j], ti[i * k + j], ii[i * k + j], d[i * k + j]);
                matches.Add(new MatOfDMatch(m));
            }
        }
        public void Dispose() { if (nativeObj != IntPtr.Zero) { Native.ks_matcher_free(nativeObj); nativeObj = IntPtr.Zero; } }
    }
}

namespace OpenCVForUnity.ImgcodecsModule
{
    using OpenCVForUnity.CoreModule;

    public static class Imgcodecs
    {
        public const int IMREAD_UNCHANGED = -1, IMREAD_GRAYSCALE = 0, IMREAD_COLOR = 1;
        public static Mat imdecode(Mat buf, int flags) { var m = new Mat(); Native.Check(Native.ks_imdecode(buf.getNativeObjAddr(), flags, m.getNativeObjAddr())); return m; }
        public static Mat imread(string filename, int flags) { var m = new Mat(); Native.Check(Native.ks_imread(filename, flags, m.getNativeObjAddr())); return m; }
    }
}

namespace OpenCVForUnity.ImgprocModule
{
    using OpenCVForUnity.CoreModule;

    public static class Imgproc
    {
        public const int INTER_NEAREST = 0, INTER_LINEAR = 1, INTER_CUBIC = 2, INTER_AREA = 3;
        public const int COLOR_BGR2BGRA = 0, COLOR_RGBA2RGB = 1, COLOR_BGRA2BGR = 1, COLOR_BGR2RGB = 4, COLOR_RGB2BGR = 4,
            COLOR_BGR2GRAY = 6, COLOR_RGB2GRAY = 7, COLOR_GRAY2BGR = 8, COLOR_GRAY2RGB = 8, COLOR_BGRA2GRAY = 10,
            COLOR_RGBA2GRAY = 11, COLOR_RGBA2BGR = 3, COLOR_BGRA2RGB = 3;
        public static void cvtColor(Mat src, Mat dst, int code) { Native.Check(Native.ks_cvt_color(src.getNativeObjAddr(), dst.getNativeObjAddr(), code)); }
        public static void resize(Mat src, Mat dst, Size dsize, double fx, double fy, int interpolation)
        {
            Native.Check(Native.ks_resize(src.getNativeObjAddr(), dst.getNativeObjAddr(), dsize.width, dsize.height, fx, fy, interpolation));
        }
    }
}
