// Minimal compile-time stand-ins for the UnityEngine, Unity.InferenceEngine and OpenCVForUnity types the
// bundle's scripts use.  Test-only: they let mcs type-check the scripts; nothing here runs.
using System;
using System.Collections.Generic;

namespace UnityEngine
{
    public class Object { }
    public class Component : Object { public Transform transform; }
    public class Behaviour : Component { }
    public class MonoBehaviour : Behaviour { }
    public class Texture2D : Object { public int width, height; }
    public class Transform : Component { public Matrix4x4 localToWorldMatrix; }
    public static class Application { public static string streamingAssetsPath = ""; }
    public class HeaderAttribute : Attribute { public HeaderAttribute(string h) { } }
    public struct Vector3 { public float x, y, z; public Vector3(float x, float y, float z) { this.x = x; this.y = y; this.z = z; } public static Vector3 one; }
    public struct Vector4 { public float x, y, z, w; public static implicit operator Vector3(Vector4 v) { return new Vector3(v.x, v.y, v.z); } }
    public struct Quaternion { public float x, y, z, w; public Quaternion(float x, float y, float z, float w) { this.x = x; this.y = y; this.z = z; this.w = w; } }
    public struct Matrix4x4
    {
        public static Matrix4x4 identity;
        public static Matrix4x4 TRS(Vector3 p, Quaternion q, Vector3 s) { throw new NotImplementedException(); }
        public Matrix4x4 inverse { get { throw new NotImplementedException(); } }
        public Quaternion rotation { get { throw new NotImplementedException(); } }
        public Vector4 GetColumn(int i) { throw new NotImplementedException(); }
        public static Matrix4x4 operator *(Matrix4x4 a, Matrix4x4 b) { throw new NotImplementedException(); }
    }
}

namespace UnityEngine.Events
{
    public class UnityEvent<T0, T1, T2> { public void Invoke(T0 a, T1 b, T2 c) { } }
}

namespace Unity.InferenceEngine
{
    public class ModelAsset : UnityEngine.Object { }
    public class Model { }
    public enum BackendType { GPUCompute, CPU, GPUPixel }
    public static class ModelLoader { public static Model Load(ModelAsset a) { throw new NotImplementedException(); } }
    public struct TensorShape { public TensorShape(params int[] d) { } }
    public class Tensor : IDisposable { public void Dispose() { } }
    public class Tensor<T> : Tensor { public Tensor(TensorShape s, T[] data) { } public T[] DownloadToArray() { throw new NotImplementedException(); } }
    public class Worker : IDisposable
    {
        public Worker(Model m, BackendType b) { }
        public void Schedule(params Tensor[] inputs) { }
        public Tensor PeekOutput(string name) { throw new NotImplementedException(); }
        public void Dispose() { }
    }
}

namespace OpenCVForUnity.CoreModule
{
    public class Mat : IDisposable
    {
        public Mat() { }
        public Mat(int rows, int cols, int type) { }
        public Mat(Mat m, Rect roi) { }
        public int rows() { return 0; }
        public int cols() { return 0; }
        public int get(int row, int col, byte[] data) { return 0; }
        public Mat clone() { return new Mat(); }
        public void Dispose() { }
    }
    public static class CvType { public const int CV_8UC4 = 24, CV_8UC1 = 0, CV_32F = 5; }
    public class Size { public Size(double w, double h) { } }
    public class Rect { public Rect(int x, int y, int w, int h) { } }
    public class MatOfByte : Mat { public MatOfByte(params byte[] a) { } }
    public class MatOfKeyPoint : Mat { }
    public class DMatch { public float distance; public int queryIdx, trainIdx; }
    public class MatOfDMatch : Mat { public DMatch[] toArray() { return new DMatch[0]; } }
}

namespace OpenCVForUnity.Features2dModule
{
    using OpenCVForUnity.CoreModule;
    public class SIFT { public static SIFT create() { return new SIFT(); } public void detectAndCompute(Mat img, Mat mask, MatOfKeyPoint kp, Mat desc) { } }
    public class DescriptorMatcher
    {
        public const int BRUTEFORCE = 2;
        public static DescriptorMatcher create(int type) { return new DescriptorMatcher(); }
        public void knnMatch(Mat q, Mat t, List<MatOfDMatch> matches, int k) { }
    }
}

namespace OpenCVForUnity.ImgcodecsModule
{
    using OpenCVForUnity.CoreModule;
    public static class Imgcodecs { public const int IMREAD_GRAYSCALE = 0; public static Mat imdecode(Mat buf, int flags) { return new Mat(); } }
}

namespace OpenCVForUnity.ImgprocModule
{
    using OpenCVForUnity.CoreModule;
    public static class Imgproc
    {
        public const int COLOR_RGBA2RGB = 1, COLOR_RGBA2GRAY = 11, INTER_AREA = 3;
        public static void cvtColor(Mat src, Mat dst, int code) { }
        public static void resize(Mat src, Mat dst, Size size, double fx, double fy, int interp) { }
    }
}

namespace OpenCVForUnity.UnityIntegration
{
    using OpenCVForUnity.CoreModule;
    public static class OpenCVMatUtils { public static void Texture2DToMat(UnityEngine.Texture2D t, Mat m) { } }
}
